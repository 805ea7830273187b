"""The plant of :mod:`labctl.sim.plant` over arrays of robots: the same equations, numpy-wide.

State per robot i lives in arrays ((x, y) [m] and φ [m/s; world frame] as (2, n), θ [rad],
wheel speeds (right, left) [rad/s] as (2, n)); commands wait in a ring of ``command_delay_ticks`` + 1 slots. Every
step of :class:`labctl.sim.plant.Plant` (wheel targets scaled and clamped, exact first-order
motor lag, midpoint integration of eq. (1), slip modulated once per tick, slopes at the start
of the tick) is done for all robots at once, in the same order of operations, so the two agree
to rounding (tests/test_sim_scale.py: within 1e-12). Noise comes from the same seeded block
stream in the same order (robot by robot, tick by tick), so the measurements agree too.

:func:`make_plant` picks this path from :data:`ARRAY_MIN_ROBOTS` robots on (below it the
per-robot Python loop is faster); the paper's three robots keep the scalar plant, bit for bit.
"""

from __future__ import annotations

import math
from functools import partial
from itertools import chain, repeat
from typing import Mapping

import numpy as np

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose, Vector2
from labctl.sim.plant import Plant, PlantConfig

ARRAY_MIN_ROBOTS = 32
"""Smallest formation the array plant serves: ``benchmarks/bench_sim_scale.py --crossover`` puts the
break-even at 30-60 robots (numpy's fixed cost per operation against ~4 us per robot in Python)."""

_TWO_PI = 2.0 * math.pi
_pose = partial(tuple.__new__, Pose)  # Pose from a 3-sequence without the Python-level __new__


def make_plant(
    config: PlantConfig, robots: dict[str, tuple[Pose, WheelGeometry]], vectorised: bool | None = None
) -> Plant | ArrayPlant:
    """The plant for ``robots``: arrays from :data:`ARRAY_MIN_ROBOTS` robots on unless ``vectorised`` says."""
    if vectorised is None:
        vectorised = len(robots) >= ARRAY_MIN_ROBOTS
    return ArrayPlant(config, robots) if vectorised else Plant(config, robots)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _band(v: np.ndarray, lo: float, hi: float, edge: float) -> np.ndarray:
    if edge <= 0.0:
        return ((lo <= v) & (v <= hi)).astype(float)
    return _smoothstep((v - lo) / edge + 0.5) * _smoothstep((hi - v) / edge + 0.5)


class ArrayPlant:
    """Several robots on one floor, as arrays. Same interface as :class:`Plant`, plus
    ``apply_array`` / ``observe_arrays`` / ``disturbance_array`` in formation order (``names``)."""

    NOISE_BLOCK = Plant.NOISE_BLOCK

    def __init__(self, config: PlantConfig, robots: dict[str, tuple[Pose, WheelGeometry]]) -> None:
        self.config = config
        self.names = list(robots)
        n = len(self.names)
        count = max(n, 1)
        poses = [pose for pose, _ in robots.values()]
        geoms = [geom for _, geom in robots.values()]
        self.xy = np.array([[float(p.x) for p in poses], [float(p.y) for p in poses]]).reshape(2, n)
        self.theta = np.array([float(p.theta) for p in poses])
        self.wheels = np.zeros((2, n))  # (right, left) [rad/s]
        self.phi = np.zeros((2, n))
        r = np.array([g.wheel_radius for g in geoms])
        b = np.array([g.wheel_base for g in geoms])
        self._inv_r, self._half_r, self._r_over_b = 1.0 / r, 0.5 * r, r / b
        self._pm_half_b = np.stack((0.5 * b, -0.5 * b))  # right: v + (b/2)ω, left: v − (b/2)ω
        self._wmax = np.array([g.wheel_speed_max for g in geoms])
        self._neg_wmax = -self._wmax
        self._cs = np.empty((2, n))
        self._sign = np.array([[-1.0], [1.0]])
        self._no_drift = np.zeros((2, n))
        self.phase = np.array([2.0 * math.pi * i / count for i in range(n)])
        delay = config.command_delay_ticks
        self._ring = np.zeros((delay + 1, n, 2))
        self._read = 0
        self._queued = delay
        self.t = 0.0
        self._rng = np.random.default_rng(config.seed)
        self._noise = np.empty((0, 3))
        self._noise_at = 0
        self._lag = (
            1.0 - math.exp(-config.h / config.substeps / config.motor_time_constant_s)
            if config.motor_time_constant_s > 0.0
            else 1.0
        )
        self._zero: Vector2 = (0.0, 0.0)

    def apply(self, commands: Mapping[str, Vector2]) -> None:
        """Issue (v [m/s], ω [rad/s]) per robot for the coming tick; robots not named get a stop."""
        rows = self.command_rows(commands)
        if rows is None:
            flat = chain.from_iterable(map(commands.get, self.names, repeat(self._zero)))
            rows = np.fromiter(flat, float, 2 * len(self.names)).reshape(-1, 2)
        self.apply_array(rows)

    def command_rows(self, commands: Mapping[str, Vector2]) -> np.ndarray | None:
        """(n, 2) commands in ``names`` order when ``commands`` carries them as arrays (``v``, ``w``
        [m/s, rad/s] over every robot, as the array tick's applied commands do), else None."""
        v, w = getattr(commands, "v", None), getattr(commands, "w", None)
        n = len(self.names)
        if not (isinstance(v, np.ndarray) and isinstance(w, np.ndarray) and v.shape == w.shape == (n,)):
            return None
        if len(commands) != n or list(commands) != self.names:
            return None
        return np.stack((v, w), axis=1)

    def apply_array(self, commands: np.ndarray) -> None:
        """Issue commands as an (n, 2) array of (v [m/s], ω [rad/s]) in ``names`` order."""
        slots = self._ring.shape[0]
        if self._queued >= slots:
            raise RuntimeError("ArrayPlant.apply called twice without advance (one command per tick)")
        self._ring[(self._read + self._queued) % slots] = commands
        self._queued += 1

    def advance(self) -> None:
        """Integrate every robot over one tick h [s] in ``substeps`` fixed steps.

        Pairs that the scalar plant computes side by side (right/left wheel, x/y, φx/φy) are
        rows of one (2, n) array here; ``a - b`` as ``a + (−1)·b`` is exact, so the rounding matches.
        """
        if self._queued == 0:
            raise RuntimeError("ArrayPlant.advance without a command for the tick (call apply first)")
        cfg = self.config
        dt = cfg.h / cfg.substeps
        slip = cfg.slip
        lag = self._lag
        cmd = self._ring[self._read]
        self._read = (self._read + 1) % self._ring.shape[0]
        self._queued -= 1
        wmax = self._wmax
        target = np.minimum(np.maximum((cmd[:, 0] + self._pm_half_b * cmd[:, 1]) * self._inv_r * cfg.wheel_speed_scale,
                                       self._neg_wmax), wmax)  # clamp to the wheel limit
        xy, theta, wheels = self.xy, self.theta, self.wheels
        drift = self._slope_drift(xy) if cfg.slopes else self._no_drift
        has_slip = bool(slip.longitudinal or slip.lateral)
        if has_slip:
            modulation = 1.0 + slip.variation * np.sin(_TWO_PI * self.t / slip.period_s + self.phase)
            k_along = -slip.longitudinal * modulation
            k_side = slip.lateral * modulation
        half_r, r_over_b, sign, cs = self._half_r, self._r_over_b, self._sign, self._cs
        phi = drift
        for _ in range(cfg.substeps):
            wheels = wheels + (target - wheels) * lag
            v = half_r * (wheels[0] + wheels[1])
            w = r_over_b * (wheels[0] - wheels[1])
            theta_mid = theta + 0.5 * w * dt
            np.cos(theta_mid, out=cs[0])  # (cos, sin) of the midpoint heading
            np.sin(theta_mid, out=cs[1])
            if has_slip:
                phi = (drift + cs * (v * k_along)) + sign * (cs[::-1] * (v * k_side))
            xy = xy + (v * cs + phi) * dt
            theta = theta + w * dt
        self.xy, self.theta, self.wheels = xy, theta, wheels
        self.phi = phi
        self.t += cfg.h

    def _slope_drift(self, xy: np.ndarray) -> np.ndarray:
        """(2, n) Σ over slopes of the downhill drift [m/s; world frame] at xy (``SlopeRegion.drift``)."""
        x, y = xy
        drift = np.zeros_like(xy)
        for slope in self.config.slopes:
            half = 0.5 * slope.edge_m
            outside = (x <= slope.x_min - half) | (x >= slope.x_max + half) | (y <= slope.y_min - half) | (
                y >= slope.y_max + half
            )
            inside = (slope.x_min + half <= x) & (x <= slope.x_max - half) & (slope.y_min + half <= y) & (
                y <= slope.y_max - half
            )
            edge = _band(x, slope.x_min, slope.x_max, slope.edge_m) * _band(y, slope.y_min, slope.y_max, slope.edge_m)
            speed = np.where(outside, 0.0, np.where(inside, 1.0, edge)) * slope.drift_gain_mps * math.sin(slope.angle_rad)
            drift = drift + speed * np.array([[math.cos(slope.downhill_rad)], [math.sin(slope.downhill_rad)]])
        return drift

    def true_pose_array(self) -> np.ndarray:
        """(n, 3) poses [m, m, rad] without noise; heading unwrapped."""
        return np.concatenate((self.xy, self.theta[None])).T

    def observe_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(true poses, noisy poses) as (n, 3) arrays; noisy headings wrapped to [-π, π)."""
        n = len(self.names)
        if self._noise.shape[0] - self._noise_at < n:
            self._refill_noise(n)
        noise = self._noise[self._noise_at : self._noise_at + n]
        self._noise_at += n
        truth = self.true_pose_array()
        measured = truth + noise
        measured[:, 2] = (self.theta + noise[:, 2] + math.pi) % _TWO_PI - math.pi
        return truth, measured

    def disturbance_array(self) -> np.ndarray:
        """(n, 2) latest φ_i [m/s; world frame]."""
        return self.phi.T

    def true_poses(self) -> dict[str, Pose]:
        """Poses [m, rad] without noise; heading unwrapped (continuous)."""
        return self._poses(self.true_pose_array())

    def disturbances(self) -> dict[str, Vector2]:
        """The latest φ_i [m/s; world frame] per robot (ground truth for plots)."""
        return dict(zip(self.names, map(tuple, self.phi.T.tolist())))

    def measure(self) -> dict[str, Pose]:
        """Noisy poses as a motion-capture system reports them; heading wrapped to [-π, π)."""
        return self.observe()[1]

    def observe(self) -> tuple[dict[str, Pose], dict[str, Pose]]:
        """(true poses as ``true_poses``, noisy poses as ``measure``) in one pass."""
        truth, measured = self.observe_arrays()
        return self._poses(truth), self._poses(measured)

    def _poses(self, rows: np.ndarray) -> dict[str, Pose]:
        return dict(zip(self.names, map(_pose, rows.tolist())))

    def _refill_noise(self, n: int) -> None:
        """Append seeded blocks (as :class:`Plant` draws them) until ``n`` rows are left."""
        cfg = self.config
        scale = (cfg.position_noise_m, cfg.position_noise_m, cfg.heading_noise_rad)
        parts = [self._noise[self._noise_at :]]
        left = parts[0].shape[0]
        while left < n:
            parts.append(self._rng.standard_normal((self.NOISE_BLOCK, 3)) * scale)
            left += self.NOISE_BLOCK
        self._noise = np.concatenate(parts)
        self._noise_at = 0
