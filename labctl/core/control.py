"""Control laws: leader and follower ADRC (eqs. 14, 16, 24, 27) and the PI baseline (section 4.1).

Every controller is split in two pure steps so the applied command — after wheel
saturation and the safety supervisor — is what the observer or integrator sees:

    out = ctrl.compute(state, measurement, reference)      # u, errors, estimates, status
    state = ctrl.update(state, out, u_applied)              # advance to the next tick

Units: errors in metres (leader x/y, follower d) and radians (follower α); commands
u = (v [m/s], ω [rad/s]). No controller uses a time derivative of any reference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

from labctl.core.kinematics import (
    TWO_PI,
    VIEW_MARGIN_RAD,
    Matrix2,
    PairMeasurement,
    Pose,
    Vector2,
    front_point,
    leader_in_view,
    wrap_angle,
)
from labctl.core.observer import ChannelState, DiscreteGPIO
from labctl.errors import ConfigurationError

STATUS_OK = "ok"
STATUS_OUT_OF_VIEW = "out_of_view"
STATUS_SINGULAR = "singular"
MIN_PAIR_DISTANCE_M = 1e-9
"""A follower's front point closer than this [m] to its leader's has no bearing α (eq. 3): its
command is a stop with status ``singular``, like the Proposition 1 guard (no division by ~0)."""

_new = tuple.__new__
"""``_new(ControlOutput, (u, e, …))``: a NamedTuple made without its generated Python ``__new__``
(half the cost; every robot, every tick)."""



@dataclass(frozen=True)
class WheelGeometry:
    """Differential-drive geometry: wheel radius r [m], wheel base b [m], wheel speed limit [rad/s].

    ``half_base`` = b/2 [m] is derived (the tick path uses it for every robot)."""

    wheel_radius: float
    wheel_base: float
    wheel_speed_max: float
    half_base: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "half_base", 0.5 * self.wheel_base)

    def to_wheels(self, v: float, omega: float) -> tuple[float, float]:
        """(ω_right, ω_left) [rad/s] for body velocities (v [m/s], ω [rad/s])."""
        half = self.half_base * omega
        return ((v + half) / self.wheel_radius, (v - half) / self.wheel_radius)

    def from_wheels(self, w_right: float, w_left: float) -> tuple[float, float]:
        """(v [m/s], ω [rad/s]) for wheel speeds [rad/s]."""
        r = self.wheel_radius
        return (0.5 * r * (w_right + w_left), r * (w_right - w_left) / self.wheel_base)


def saturate_wheels(u: Vector2, geometry: WheelGeometry) -> tuple[Vector2, bool]:
    """Scale (v, ω) so both wheel speeds stay within the limit, keeping the direction of (v, ω).

    Returns the command and whether it was scaled. A non-finite command becomes a stop.
    """
    v, omega = u
    if not (math.isfinite(v) and math.isfinite(omega)):
        return (0.0, 0.0), True
    # max(|ω_r|, |ω_l|) = (|v| + |b ω / 2|) / r
    peak = (abs(v) + abs(geometry.half_base * omega)) / geometry.wheel_radius
    if peak <= geometry.wheel_speed_max:
        return u, False
    scale = geometry.wheel_speed_max / peak
    return (v * scale, omega * scale), True


class ControlOutput(NamedTuple):
    """One controller's result for one tick.

    u: raw command (v [m/s], ω [rad/s]) before saturation; e: tracking error (leader: χ − χ* [m];
    follower: (d − d* [m], α − α* [rad])); z_hat: total-disturbance estimate Φ̂ per channel
    (for PI: the integral term, which plays the same role); status: ok / out_of_view / singular;
    input_matrix: the matrix M with ė = M u + Φ used by ``update``; reference: the set-point
    of this tick (leader χ* [m]; follower (d* [m], α* [rad])).
    """

    u: Vector2
    e: Vector2
    z_hat: Vector2
    status: str
    input_matrix: Matrix2
    reference: Vector2 = (0.0, 0.0)


def _check_pair(name: str, values: Vector2) -> Vector2:
    a, b = float(values[0]), float(values[1])
    if not (math.isfinite(a) and math.isfinite(b) and a > 0.0 and b > 0.0):
        raise ConfigurationError(f"{name} must be two positive numbers, got {values!r}")
    return (a, b)


def leader_error(pose: Pose, reference: Vector2, l: float) -> Vector2:
    """e_χn = χ_n − χ* [m; world frame] (eq. 17)."""
    chi = front_point(pose, l)
    return (chi[0] - reference[0], chi[1] - reference[1])


def follower_error(eta: PairMeasurement, eta_ref: PairMeasurement) -> Vector2:
    """e_ij = η_ij − η*_ij with the angle error wrapped to [-π, π) (eq. 8)."""
    return (eta.d - eta_ref.d, wrap_angle(eta.alpha - eta_ref.alpha))


class _GpioLaw:
    """Shared ADRC machinery: two GPIO channels and the proportional gain K = W̄² (eqs. 16, 27).

    The observers are always fed the command actually applied (after wheel saturation and the
    safety supervisor), so ẑ never winds up on a command that was not executed. With
    ``saturation_aware`` they also hold the disturbance estimates ẑ (conditional integration)
    on ticks where the applied command differs from the computed one; ê still advances.
    """

    saturation_aware: bool = False

    def __init__(
        self, h: float, zeta: Vector2, omega: Vector2, wbar: Vector2, extended_states: int, saturation_aware: bool = False
    ) -> None:
        self.saturation_aware = saturation_aware
        zeta = _check_pair("zeta", zeta)
        omega = _check_pair("omega", omega)
        wbar = _check_pair("wbar", wbar)
        self.h = h
        self.channels = tuple(
            DiscreteGPIO.design(z, w, h, extended_states) for z, w in zip(zeta, omega)
        )
        self.k = (wbar[0] ** 2, wbar[1] ** 2)
        # with one extended state, the two 2x2 steps are written out (hot path: every robot, every tick)
        self._flat = (
            tuple(c for ch in self.channels for c in (*ch.ad[0], *ch.ad[1], *ch.bd[0], *ch.bd[1]))
            if extended_states == 1
            else None
        )

    def initial_state(self, e: Vector2) -> tuple[ChannelState, ChannelState]:
        return (self.channels[0].initial(e[0]), self.channels[1].initial(e[1]))

    def update(
        self, state: tuple[ChannelState, ChannelState], out: ControlOutput, u_applied: Vector2
    ) -> tuple[ChannelState, ChannelState]:
        """Advance both channels with the applied command u [v m/s, ω rad/s]: x ← Ad x + Bd (b, e)."""
        x0, x1 = state
        new = self._advance(x0, x1, out, u_applied)
        if self.saturation_aware and u_applied != out.u:
            return _held(x0, x1, new)
        return new

    def _advance(self, x0: ChannelState, x1: ChannelState, out: ControlOutput, u: Vector2) -> tuple[ChannelState, ChannelState]:
        (m11, m12), (m21, m22) = out.input_matrix
        v, w = u
        b0, b1 = m11 * v + m12 * w, m21 * v + m22 * w
        e0, e1 = out.e
        flat = self._flat
        if flat is None:
            ch0, ch1 = self.channels
            return (ch0.step(x0, b0, e0), ch1.step(x1, b1, e1))
        p00, p01, p10, p11, q00, q01, q10, q11, r00, r01, r10, r11, s00, s01, s10, s11 = flat
        y0, y1 = x0
        z0, z1 = x1
        return (
            (p00 * y0 + p01 * y1 + q00 * b0 + q01 * e0, p10 * y0 + p11 * y1 + q10 * b0 + q11 * e0),
            (r00 * z0 + r01 * z1 + s00 * b1 + s01 * e1, r10 * z0 + r11 * z1 + s10 * b1 + s11 * e1),
        )


def _held(x0: ChannelState, x1: ChannelState, new: tuple[ChannelState, ChannelState]) -> tuple[ChannelState, ChannelState]:
    """``new`` with the disturbance estimates ẑ held at x0/x1's (``saturation_aware``: the applied
    command differs from the computed one); ê advances."""
    return ((new[0][0],) + x0[1:], (new[1][0],) + x1[1:])


class LeaderADRC(_GpioLaw):
    """Leader ADRC: u_n = −A_n⁻¹ (K_n e + Φ̂_n) (eq. 24), K_n = W̄_n² (eq. 27), GPIO of eq. (21).

    State: per channel (x, y) the observer state (ê, ẑ₁, …).
    """

    def __init__(
        self,
        l: float,
        h: float,
        zeta: Vector2 = (7.0, 7.0),
        omega: Vector2 = (40.0, 40.0),
        wbar: Vector2 = (1.2, 1.2),
        extended_states: int = 1,
        saturation_aware: bool = False,
    ) -> None:
        super().__init__(h, zeta, omega, wbar, extended_states, saturation_aware)
        self.l = l

    def compute(self, state: tuple[ChannelState, ChannelState], pose: Pose, reference: Vector2) -> ControlOutput:
        """Command for the leader at pose [m, rad] tracking the reference point χ* [m]."""
        return _leader_command(pose, reference, self.l, self.k, (state[0][1], state[1][1]))


def _leader_command(pose: Pose, reference: Vector2, l: float, k: Vector2, correction: Vector2) -> ControlOutput:
    """u_n = −A_n⁻¹ (K e + correction) (eq. 24 / PI of section 4.1).

    A_n = [[cos θ, −l sin θ], [sin θ, l cos θ]] (eq. 2), det A_n = l, so
    A_n⁻¹ = [[cos θ, sin θ], [−sin θ / l, cos θ / l]].
    """
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    e = (x + l * c - reference[0], y + l * s - reference[1])
    r0 = -(k[0] * e[0] + correction[0])
    r1 = -(k[1] * e[1] + correction[1])
    u = (c * r0 + s * r1, (c * r1 - s * r0) / l)
    return _new(ControlOutput, (u, e, correction, STATUS_OK, ((c, -l * s), (s, l * c)), reference))


class FollowerADRC(_GpioLaw):
    """Follower ADRC: u_i = B_ij⁻¹ (K_i e_ij + Φ̂_ij) (eq. 14), K_i = W̄_i² (eq. 16), GPIO of eq. (11).

    Uses only η_ij = (d, α). When |det B_ij| < ``singular_margin`` (Proposition 1) the
    command is a stop and the status says ``singular`` instead of dividing by ~0; past
    |α| = π/2 + ``view_margin_rad`` the status says ``out_of_view`` (kinematics.leader_in_view).

    Reference steps (like α* = π/2 → π/4): e = η − η* jumps by −Δη* at a known instant, so
    the observer's ê is shifted by the same amount instead of reading the step as a
    disturbance (which would kick Φ̂ by ~λ₁·Δη* and drive the robot backwards).
    State: (channel d, channel α, η* of the previous tick).
    """

    def initial_state(self, e: Vector2, reference: Vector2 | None = None):  # type: ignore[override]
        return super().initial_state(e) + (reference,)

    def update(self, state, out: ControlOutput, u_applied: Vector2):  # type: ignore[override]
        ch_d, ch_a, previous = state
        reference = out.reference
        if previous is not None and previous != reference:
            shift_d = reference[0] - previous[0]
            shift_a = wrap_angle(reference[1] - previous[1])
            ch_d = (ch_d[0] - shift_d,) + ch_d[1:]
            ch_a = (ch_a[0] - shift_a,) + ch_a[1:]
        new = self._advance(ch_d, ch_a, out, u_applied)
        if self.saturation_aware and u_applied != out.u:
            new = _held(ch_d, ch_a, new)
        return (new[0], new[1], reference)

    def __init__(
        self,
        l: float,
        h: float,
        zeta: Vector2 = (4.0, 4.0),
        omega: Vector2 = (30.0, 30.0),
        wbar: Vector2 = (1.2, 1.2),
        extended_states: int = 1,
        singular_margin: float = 0.05,
        view_margin_rad: float = VIEW_MARGIN_RAD,
        saturation_aware: bool = False,
    ) -> None:
        super().__init__(h, zeta, omega, wbar, extended_states, saturation_aware)
        self.l = l
        self.singular_margin = singular_margin
        self.view_margin_rad = view_margin_rad

    def compute(
        self, state: tuple[ChannelState, ChannelState], eta: PairMeasurement, eta_ref: PairMeasurement
    ) -> ControlOutput:
        """Command for the follower measuring η = (d [m], α [rad]) with reference η*."""
        z_hat = (state[0][1], state[1][1])
        return _follower_command(z_hat, self.k, eta, eta_ref, self.l, self.singular_margin, self.view_margin_rad)


def _follower_command(
    correction: Vector2,
    k: Vector2,
    eta: PairMeasurement,
    eta_ref: PairMeasurement,
    l: float,
    singular_margin: float,
    view_margin_rad: float = VIEW_MARGIN_RAD,
) -> ControlOutput:
    """u = B_ij⁻¹ (K e + correction) (eq. 14 / PI of section 4.1) with the Proposition 1 guard.

    B_ij = [[cos α, −l sin α], [−sin α / d, −(1 + (l/d) cos α)]] (eq. 6), det B_ij = −(l/d + cos α).
    """
    d, alpha = eta
    d_ref, alpha_ref = eta_ref
    e = (d - d_ref, (alpha - alpha_ref + math.pi) % TWO_PI - math.pi)  # α error wrapped as kinematics.wrap_angle
    reference = (d_ref, alpha_ref)
    if not d > MIN_PAIR_DISTANCE_M:  # coincident front points: no bearing, B_ij undefined
        return ControlOutput((0.0, 0.0), e, correction, STATUS_SINGULAR, ((0.0, 0.0), (0.0, 0.0)), reference)
    c, s = math.cos(alpha), math.sin(alpha)
    l_d = l / d
    b11 = c
    b12 = -l * s
    b21 = -s / d
    b22 = -(1.0 + l_d * c)
    minus_b = ((-b11, -b12), (-b21, -b22))
    det = -(l_d + c)
    if abs(det) < singular_margin:
        return ControlOutput((0.0, 0.0), e, correction, STATUS_SINGULAR, minus_b, reference)
    status = STATUS_OK if leader_in_view(alpha, view_margin_rad) else STATUS_OUT_OF_VIEW
    r0 = k[0] * e[0] + correction[0]
    r1 = k[1] * e[1] + correction[1]
    v, omega = (b22 * r0 - b12 * r1) / det, (b11 * r1 - b21 * r0) / det
    if not (math.isfinite(v) and math.isfinite(omega)):  # an overflow (a disturbance estimate run away): no command
        return ControlOutput((0.0, 0.0), e, correction, STATUS_SINGULAR, minus_b, reference)
    return _new(ControlOutput, ((v, omega), e, correction, status, minus_b, reference))


def pi_gains(wbar: Vector2) -> tuple[Vector2, Vector2]:
    """PI gains of section 4.1: W_PI = W̄²/2, K_P = 2 W_PI, K_I = W_PI². Returns (K_P, K_I)."""
    wbar = _check_pair("wbar", wbar)
    w_pi = (wbar[0] ** 2 / 2.0, wbar[1] ** 2 / 2.0)
    return (2.0 * w_pi[0], 2.0 * w_pi[1]), (w_pi[0] ** 2, w_pi[1] ** 2)


class _PiLaw:
    """Shared PI machinery. State: the error integrals ∫e dt per channel.

    The integral is frozen on ticks where the applied command differs from the raw one
    (saturation or a supervisor stop): conditional-integration anti-windup.
    """

    def __init__(self, h: float, wbar: Vector2) -> None:
        self.h = h
        self.kp, self.ki = pi_gains(wbar)

    def initial_state(self, e: Vector2, reference: Vector2 | None = None) -> Vector2:
        return (0.0, 0.0)

    def update(self, state: Vector2, out: ControlOutput, u_applied: Vector2) -> Vector2:
        if u_applied != out.u:
            return state
        return (state[0] + self.h * out.e[0], state[1] + self.h * out.e[1])

    def _integral_term(self, state: Vector2) -> Vector2:
        return (self.ki[0] * state[0], self.ki[1] * state[1])


class LeaderPI(_PiLaw):
    """Leader PI: u_n = −A_n⁻¹ (K_P e + K_I ∫e) (section 4.1)."""

    def __init__(self, l: float, h: float, wbar: Vector2 = (1.2, 1.2)) -> None:
        super().__init__(h, wbar)
        self.l = l

    def compute(self, state: Vector2, pose: Pose, reference: Vector2) -> ControlOutput:
        return _leader_command(pose, reference, self.l, self.kp, self._integral_term(state))


class FollowerPI(_PiLaw):
    """Follower PI: u_i = B_ij⁻¹ (K_P e + K_I ∫e) (section 4.1); singular guard as in FollowerADRC."""

    def __init__(
        self,
        l: float,
        h: float,
        wbar: Vector2 = (1.2, 1.2),
        singular_margin: float = 0.05,
        view_margin_rad: float = VIEW_MARGIN_RAD,
    ) -> None:
        super().__init__(h, wbar)
        self.l = l
        self.singular_margin = singular_margin
        self.view_margin_rad = view_margin_rad

    def compute(self, state: Vector2, eta: PairMeasurement, eta_ref: PairMeasurement) -> ControlOutput:
        return _follower_command(
            self._integral_term(state), self.kp, eta, eta_ref, self.l, self.singular_margin, self.view_margin_rad
        )
