"""The plant model of labctl.sim.plant as array functions of the command history.

Per tick k the command (v, ω) issued ``delay`` ticks earlier becomes wheel targets
T = clamp(s · (v ± (b/2) ω) / r, ±w_max); the wheels follow through a first-order lag of time
constant τ [s], integrated in ``substeps`` steps of dt = h / substeps exactly as the simulator
does (the wheel speed after each substep is the one the body moves with). The body then moves
as eq. (1). Everything here depends on the commands only, never on the measured poses, so a
candidate (τ, delay, s) gives the motion the robot should have made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Wheels:
    """Wheel radius r [m], wheel base b [m], speed limit w_max [rad/s]; tick h [s], substeps per tick."""

    radius: float
    base: float
    speed_max: float
    h: float
    substeps: int


def wheel_targets(command: np.ndarray, wheels: Wheels, scale: float) -> np.ndarray:
    """Clamped wheel-speed targets [rad/s], shape (ticks, robots, 2) = (right, left), from
    commands (ticks, robots, 2) = (v [m/s], ω [rad/s])."""
    v, w = command[..., 0], command[..., 1]
    half_b = 0.5 * wheels.base
    right = (v + half_b * w) * (scale / wheels.radius)
    left = (v - half_b * w) * (scale / wheels.radius)
    return np.clip(np.stack([right, left], axis=-1), -wheels.speed_max, wheels.speed_max)


def lag_factors(tau: float, wheels: Wheels) -> tuple[float, float]:
    """(A, S): the wheel speed's decay over one tick, A = e^(−h/τ), and the substep sum
    S = Σ_{i=1..n} α^i with α = e^(−dt/τ) (the tick's travel in units of dt); τ = 0 is no lag."""
    n = wheels.substeps
    if tau <= 0.0:
        return 0.0, 0.0
    alpha = math.exp(-wheels.h / n / tau)
    return alpha**n, sum(alpha**i for i in range(1, n + 1))


def tick_travel(targets: np.ndarray, tau: float, delay: int, wheels: Wheels) -> np.ndarray:
    """Wheel angle travelled during each tick [rad], same shape as ``targets``.

    The wheel speed at the start of tick k is W_k = Σ_{j<k} A^(k−1−j) (1 − A) T_{j−delay}
    (at rest before the first command); during tick k it travels dt · (n T + (W_k − T) S).
    The sum is a convolution, done by FFT over the whole run.
    """
    n_ticks = targets.shape[0]
    shifted = np.zeros_like(targets)
    if delay < n_ticks:
        shifted[delay:] = targets[: n_ticks - delay]
    a, s = lag_factors(tau, wheels)
    start = np.zeros_like(shifted)
    if a > 0.0:
        length = min(n_ticks, math.ceil(math.log(1e-12) / math.log(a)) + 1)
        kernel = (1.0 - a) * a ** np.arange(length)
        size = 1 << math.ceil(math.log2(n_ticks + length))
        spectrum = np.fft.rfft(shifted, size, axis=0) * np.fft.rfft(kernel, size)[:, None, None]
        start[1:] = np.fft.irfft(spectrum, size, axis=0)[: n_ticks - 1]
    else:
        start[1:] = shifted[:-1]
    dt = wheels.h / wheels.substeps
    return dt * (wheels.substeps * shifted + (start - shifted) * s)


def body_travel(travel: np.ndarray, wheels: Wheels) -> tuple[np.ndarray, np.ndarray]:
    """(distance [m], heading change [rad]) per tick and robot from the wheels' travel (eq. 1)."""
    right, left = travel[..., 0], travel[..., 1]
    r = wheels.radius
    return 0.5 * r * (right + left), r / wheels.base * (right - left)
