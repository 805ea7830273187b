"""The loop certificate of a profile: every robot's every channel, analysed before anything moves.

Per robot and channel (leader x, y; follower d, α) the discrete closed loop of the profile's
controller (ADRC with its GPIO, or PI) and its ``plant`` model (tick h, motor lag, command delay,
wheel-speed scale; labctl.stability.loop) is checked against the profile's ``certificate``
limits: spectral radius, gain margin [dB], phase margin [deg], delay margin [ticks].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from labctl.errors import ConfigurationError
from labctl.stability.loop import (
    adrc_controller, channel_plant, closed_loop, loop_transfer, pi_controller, spectral_radius,
)
from labctl.stability.margins import loop_margins

if TYPE_CHECKING:
    from labctl.profile import Profile
    from labctl.profile_sections import CertificateSpec

class UncertifiedLoopError(ConfigurationError):
    """A profile's loop is unstable or below the certificate's margins (``sim``, ``run``, ``agent`` refuse it)."""


LEADER_CHANNELS = ("x", "y")
FOLLOWER_CHANNELS = ("d", "alpha")


@dataclass(frozen=True)
class LoopGains:
    """What the loop was built from: controller 'adrc' or 'pi', ζ [-], ω [rad/s], W̄, extended states m."""

    controller: str
    wbar: float
    zeta: float = math.nan
    omega: float = math.nan
    extended_states: int = 0

    def describe(self) -> str:
        if self.controller == "pi":
            return f"PI W̄={self.wbar:g}"
        return f"ζ={self.zeta:g}, ω={self.omega:g} rad/s, W̄={self.wbar:g}, m={self.extended_states}"


@dataclass(frozen=True)
class LoopCertificate:
    """One robot's channel: spectral radius [-], margins (gain dB, phase deg, delay s and ticks), verdict."""

    robot: str
    channel: str
    spectral_radius: float
    gain_margin_db: float
    phase_margin_deg: float
    delay_margin_s: float
    delay_margin_ticks: float
    passed: bool
    reasons: list[str] = field(default_factory=list)
    gains: LoopGains | None = None
    crossover_hz: float = math.nan
    gain_reduction_margin_db: float = math.inf

    def summary(self) -> str:
        """One line: robot, channel, gains and what failed (for refusals)."""
        gains = f" ({self.gains.describe()})" if self.gains is not None else ""
        return f"robot {self.robot} channel {self.channel}{gains}: {'; '.join(self.reasons) or 'certified'}"


@dataclass(frozen=True)
class ProfileCertificate:
    """Every loop of a profile; ``passed`` when all of them are."""

    profile: str
    loops: list[LoopCertificate]
    limits: dict[str, float]

    @property
    def passed(self) -> bool:
        return all(loop.passed for loop in self.loops)

    def failures(self) -> list[LoopCertificate]:
        return [loop for loop in self.loops if not loop.passed]

    def refusal(self) -> str | None:
        """One line naming the first failing loop (robot, channel, gains, margin), or None when certified."""
        failed = self.failures()
        if not failed:
            return None
        more = f"; and {len(failed) - 1} more loop{'s' if len(failed) > 2 else ''}" if len(failed) > 1 else ""
        return f"profile {self.profile}: loop not certified: {failed[0].summary()}{more}"

    def record(self) -> dict:
        """What a session records: verdict, limits and the failing loops' summaries."""
        return {"passed": self.passed, "limits": self.limits, "failures": [loop.summary() for loop in self.failures()]}


@dataclass(frozen=True)
class Analysis:
    """Spectral radius and margins of one loop, before comparing with limits.

    An unstable loop has no margin: gain and delay margins are 0, the phase margin at most 0."""

    spectral_radius: float
    gain_margin_db: float
    gain_reduction_margin_db: float
    phase_margin_deg: float
    delay_margin_s: float
    delay_margin_ticks: float
    crossover_hz: float


def analyse_loop(gains: LoopGains, h: float, lag_s: float, delay_ticks: int, scale: float = 1.0) -> Analysis:
    """Spectral radius and margins of one channel at tick h [s], motor lag [s], command delay [ticks], wheel-speed scale."""
    plant = channel_plant(h, lag_s, delay_ticks, scale)
    if gains.controller == "pi":
        ctrl = pi_controller(gains.wbar, h)
    else:
        ctrl = adrc_controller(gains.zeta, gains.omega, gains.wbar, gains.extended_states, h)
    rho = spectral_radius(closed_loop(plant, ctrl))
    m = loop_margins(*loop_transfer(plant, ctrl), h)
    hz = m.crossover_rad_s / (2.0 * math.pi)
    if not rho < 1.0:
        return Analysis(rho, 0.0, 0.0, min(m.phase_deg, 0.0), 0.0, 0.0, hz)
    return Analysis(rho, float(m.gain_db), float(m.gain_reduction_db), float(m.phase_deg), m.delay_s, m.delay_s / h, hz)


def judge(analysis: Analysis, limits: CertificateSpec) -> list[str]:
    """The limits a loop misses, worded for a user (empty when it passes; an unstable loop: that alone)."""
    a = analysis
    if not a.spectral_radius < 1.0:  # no margin to speak of: the one reason
        where = f" (phase margin {a.phase_margin_deg:.1f}° at {a.crossover_hz:.1f} Hz)" if math.isfinite(a.crossover_hz) else ""
        return [f"unstable: closed-loop spectral radius {a.spectral_radius:.4f} >= 1{where}"]
    reasons = []
    if a.spectral_radius > limits.max_spectral_radius:
        reasons.append(f"spectral radius {a.spectral_radius:.4f} > certificate.max_spectral_radius {limits.max_spectral_radius:g}")
    if a.gain_margin_db < limits.min_gain_margin_db:
        reasons.append(f"gain margin {a.gain_margin_db:.1f} dB < certificate.min_gain_margin_db {limits.min_gain_margin_db:g}")
    if a.gain_reduction_margin_db < limits.min_gain_margin_db:
        reasons.append(f"gain reduction margin {a.gain_reduction_margin_db:.1f} dB < "
                       f"certificate.min_gain_margin_db {limits.min_gain_margin_db:g} (unstable with less loop gain)")
    if a.phase_margin_deg < limits.min_phase_margin_deg:
        reasons.append(f"phase margin {a.phase_margin_deg:.1f}° < certificate.min_phase_margin_deg {limits.min_phase_margin_deg:g}")
    if a.delay_margin_ticks < limits.min_delay_margin_ticks:
        reasons.append(f"delay margin {a.delay_margin_ticks:.2f} ticks < certificate.min_delay_margin_ticks {limits.min_delay_margin_ticks:g}")
    return reasons


def profile_loops(profile: Profile) -> list[tuple[str, str, LoopGains]]:
    """(robot, channel, gains) for every robot of the formation (leader first) and both its channels."""
    graph = profile.graph()
    loops = []
    for name in graph.order:
        leader = graph.leader_of[name] is None
        channels = LEADER_CHANNELS if leader else FOLLOWER_CHANNELS
        for i, channel in enumerate(channels):
            if profile.controller == "pi":
                gains = LoopGains("pi", profile.pi_gains.wbar[i])
            else:
                g = profile.leader_gains if leader else profile.follower_gains
                gains = LoopGains("adrc", g.wbar[i], g.zeta[i], g.omega[i], g.extended_states)
            loops.append((name, channel, gains))
    return loops


def certify_profile(profile: Profile) -> ProfileCertificate:
    """The certificate of every loop of ``profile`` against ``profile.certificate`` (a few ms)."""
    plant, limits = profile.plant, profile.certificate
    cache: dict[LoopGains, Analysis] = {}
    loops = []
    for robot, channel, gains in profile_loops(profile):
        if gains not in cache:
            cache[gains] = analyse_loop(
                gains, profile.tick_s, plant.motor_time_constant_s, plant.command_delay_ticks, plant.wheel_speed_scale
            )
        a = cache[gains]
        reasons = judge(a, limits)
        loops.append(LoopCertificate(
            robot, channel, a.spectral_radius, a.gain_margin_db, a.phase_margin_deg, a.delay_margin_s,
            a.delay_margin_ticks, not reasons, reasons, gains, a.crossover_hz, a.gain_reduction_margin_db,
        ))
    return ProfileCertificate(profile.name, loops, limits.model_dump())
