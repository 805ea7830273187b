"""Plant simulator: perturbed unicycle kinematics of eq. (1) for a set of robots.

Per robot, per integration substep dt = h / substeps:

1. the command (v, ω) issued ``command_delay_ticks`` ticks ago becomes wheel-speed
   targets, scaled by ``wheel_speed_scale`` (the real wheels' speed per commanded speed: motor
   gain, radius error) and clamped to the wheels' physical limit [rad/s];
2. the wheels follow their targets through a first-order motor lag (time constant τ [s],
   integrated exactly);
3. the body moves as ξ̇ = G(θ) u + φ (eq. 1), integrated with the midpoint heading, where
   φ = [φx, φy] [m/s; world frame] sums
   - wheel slip: longitudinal (a fraction of v lost along the heading) and lateral (a
     fraction of v sideways, to the left for positive values), each modulated by a slow
     sinusoid (evaluated once per tick) so the disturbance is smooth, bounded and
     time-varying (Assumption 1);
   - slopes: inside a rectangle of the arena, with smooth edges, a drift of
     ``drift_gain · sin(angle)`` [m/s] pointing downhill (evaluated at the start of each
     tick: it varies over the edge width, centimetres, far slower than a tick).

Measurements are the true poses plus Gaussian noise (VICON-like, 0.5 mm), drawn from a
seeded generator so runs repeat exactly. The plant is pure computation: no clock, no I/O.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass, field

import numpy as np

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose, Vector2


@dataclass(frozen=True)
class SlipModel:
    """Wheel slip: fractions of v lost longitudinally / pushed laterally, modulated by
    (1 + variation · sin(2π t / period_s + phase)), with phase spread across robots."""

    longitudinal: float = 0.0
    lateral: float = 0.0
    variation: float = 0.0
    period_s: float = 6.0


@dataclass(frozen=True)
class SlopeRegion:
    """A sloped rectangle x ∈ [x_min, x_max], y ∈ [y_min, y_max] [m] with smooth edges of ``edge_m``.

    Inside it a robot drifts downhill (direction ``downhill_rad`` in the world frame) at
    ``drift_gain_mps · sin(angle_rad)`` [m/s].
    """

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    angle_rad: float = math.radians(10.0)
    downhill_rad: float = 0.0
    drift_gain_mps: float = 0.25
    edge_m: float = 0.05

    def weight(self, x: float, y: float) -> float:
        """0 outside, 1 inside, smoothstep across the edges."""
        half = 0.5 * self.edge_m
        if x <= self.x_min - half or x >= self.x_max + half or y <= self.y_min - half or y >= self.y_max + half:
            return 0.0
        if self.x_min + half <= x <= self.x_max - half and self.y_min + half <= y <= self.y_max - half:
            return 1.0
        return _band(x, self.x_min, self.x_max, self.edge_m) * _band(y, self.y_min, self.y_max, self.edge_m)

    def drift(self, x: float, y: float) -> Vector2:
        w = self.weight(x, y)
        if w == 0.0:
            return (0.0, 0.0)
        speed = w * self.drift_gain_mps * math.sin(self.angle_rad)
        return (speed * math.cos(self.downhill_rad), speed * math.sin(self.downhill_rad))


_TWO_PI = 2.0 * math.pi


def _smoothstep(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def _band(v: float, lo: float, hi: float, edge: float) -> float:
    if edge <= 0.0:
        return 1.0 if lo <= v <= hi else 0.0
    return _smoothstep((v - lo) / edge + 0.5) * _smoothstep((hi - v) / edge + 0.5)


@dataclass(frozen=True)
class PlantConfig:
    """Simulator settings. h: control tick [s]; substeps per tick (integration step h/substeps)."""

    h: float = 0.005
    substeps: int = 2
    motor_time_constant_s: float = 0.02
    command_delay_ticks: int = 0
    wheel_speed_scale: float = 1.0
    position_noise_m: float = 0.0005
    heading_noise_rad: float = 0.002
    slip: SlipModel = field(default_factory=SlipModel)
    slopes: tuple[SlopeRegion, ...] = ()
    seed: int = 0


class _RobotPlant:
    __slots__ = ("geometry", "x", "y", "theta", "w_right", "w_left", "queue", "phase", "phi", "consts")

    def __init__(self, pose: Pose, geometry: WheelGeometry, delay: int, phase: float) -> None:
        self.geometry = geometry
        r, b = geometry.wheel_radius, geometry.wheel_base
        # (1/r, b/2, r/2, r/b, wheel limit): the per-substep arithmetic without attribute lookups
        self.consts = (1.0 / r, 0.5 * b, 0.5 * r, r / b, geometry.wheel_speed_max)
        self.x, self.y, self.theta = float(pose.x), float(pose.y), float(pose.theta)
        self.w_right = 0.0
        self.w_left = 0.0
        self.queue: collections.deque[tuple[float, float]] = collections.deque([(0.0, 0.0)] * delay)
        self.phase = phase
        self.phi: Vector2 = (0.0, 0.0)


class Plant:
    """Several robots on one floor. ``apply`` commands, ``advance`` one tick, ``measure`` poses."""

    NOISE_BLOCK = 4096

    def __init__(self, config: PlantConfig, robots: dict[str, tuple[Pose, WheelGeometry]]) -> None:
        self.config = config
        n = max(len(robots), 1)
        self.robots = {
            name: _RobotPlant(pose, geom, config.command_delay_ticks, 2.0 * math.pi * i / n)
            for i, (name, (pose, geom)) in enumerate(robots.items())
        }
        self.names = list(robots)
        self.t = 0.0
        self._rng = np.random.default_rng(config.seed)
        self._noise: list[list[float]] = []
        self._lag = (
            1.0 - math.exp(-config.h / config.substeps / config.motor_time_constant_s)
            if config.motor_time_constant_s > 0.0
            else 1.0
        )

    def apply(self, commands: dict[str, Vector2]) -> None:
        """Issue (v [m/s], ω [rad/s]) per robot for the coming tick; robots not named get a stop."""
        for name, robot in self.robots.items():
            robot.queue.append(commands.get(name, (0.0, 0.0)))

    def advance(self) -> None:
        """Integrate every robot over one tick h [s] in ``substeps`` fixed steps."""
        cfg = self.config
        n_sub = cfg.substeps
        dt = cfg.h / n_sub
        slip = cfg.slip
        has_slip = bool(slip.longitudinal or slip.lateral)
        slopes = cfg.slopes
        lag = self._lag
        scale = cfg.wheel_speed_scale
        cos, sin = math.cos, math.sin
        for robot in self.robots.values():
            v_cmd, w_cmd = robot.queue.popleft()
            inv_r, half_b, half_r, r_over_b, wmax = robot.consts
            target_r = (v_cmd + half_b * w_cmd) * inv_r * scale
            target_l = (v_cmd - half_b * w_cmd) * inv_r * scale
            if target_r > wmax:
                target_r = wmax
            elif target_r < -wmax:
                target_r = -wmax
            if target_l > wmax:
                target_l = wmax
            elif target_l < -wmax:
                target_l = -wmax
            x, y, theta = robot.x, robot.y, robot.theta
            w_right, w_left = robot.w_right, robot.w_left
            sx = sy = 0.0
            for slope in slopes:
                dx, dy = slope.drift(x, y)
                sx += dx
                sy += dy
            px = py = 0.0
            k_along = k_side = 0.0
            if has_slip:
                modulation = 1.0 + slip.variation * sin(_TWO_PI * self.t / slip.period_s + robot.phase)
                k_along = -slip.longitudinal * modulation
                k_side = slip.lateral * modulation
            for _ in range(n_sub):
                w_right += (target_r - w_right) * lag
                w_left += (target_l - w_left) * lag
                v = half_r * (w_right + w_left)
                w = r_over_b * (w_right - w_left)
                theta_mid = theta + 0.5 * w * dt
                c, s = cos(theta_mid), sin(theta_mid)
                along, side = v * k_along, v * k_side
                px = sx + c * along - s * side
                py = sy + s * along + c * side
                x += (v * c + px) * dt
                y += (v * s + py) * dt
                theta += w * dt
            robot.x, robot.y, robot.theta = x, y, theta
            robot.w_right, robot.w_left = w_right, w_left
            robot.phi = (px, py)
        self.t += cfg.h

    def true_poses(self) -> dict[str, Pose]:
        """Poses [m, rad] without noise; heading unwrapped (continuous)."""
        return {name: Pose(r.x, r.y, r.theta) for name, r in self.robots.items()}

    def disturbances(self) -> dict[str, Vector2]:
        """The latest φ_i [m/s; world frame] per robot (ground truth for plots)."""
        return {name: r.phi for name, r in self.robots.items()}

    def measure(self) -> dict[str, Pose]:
        """Noisy poses as a motion-capture system reports them; heading wrapped to [-π, π)."""
        return self.observe()[1]

    def observe(self) -> tuple[dict[str, Pose], dict[str, Pose]]:
        """(true poses as ``true_poses``, noisy poses as ``measure``) in one pass."""
        truth, measured = {}, {}
        pi, two_pi = math.pi, _TWO_PI
        new = tuple.__new__  # Pose without its generated __new__ (two per robot per tick)
        if len(self._noise) < len(self.robots):
            self._refill_noise()
        pop = self._noise.pop
        for name, r in self.robots.items():
            x, y, theta = r.x, r.y, r.theta
            nx, ny, nt = pop()
            truth[name] = new(Pose, (x, y, theta))
            measured[name] = new(Pose, (x + nx, y + ny, (theta + nt + pi) % two_pi - pi))
        return truth, measured

    def _refill_noise(self) -> None:
        cfg = self.config
        block = self._rng.standard_normal((self.NOISE_BLOCK, 3)) * (
            cfg.position_noise_m,
            cfg.position_noise_m,
            cfg.heading_noise_rad,
        )
        self._noise = block[::-1].tolist() + self._noise
