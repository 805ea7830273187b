"""Slip statistics from the per-block slip coefficients of the fit (labctl.identification.fit).

Per block the fit gives the fraction of the model's travel lost along the heading (k_along =
1 − c₁/s) and pushed across it (k_side = c₂/s). The simulator's slip (labctl.sim.plant) is
k = slip · (1 + variation · sin(2π t / period + phase_robot)) on both, so: the slip fractions
are the travel-weighted means, the period is the peak of the pooled weighted periodogram, the
variation the least-squares ratio of the sinusoids' amplitudes to the means. The residual
velocity disturbance φ [m/s, body frame] of a block is (−k_along, k_side) times its mean speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SlipSeries:
    """Per used block: time [s] of its centre, robot index, k_along, k_side [-], mean speed [m/s]
    and the weight of the block (its travel [m])."""

    t: np.ndarray
    robot: np.ndarray
    k: np.ndarray
    speed: np.ndarray
    weight: np.ndarray


@dataclass(frozen=True)
class SlipStats:
    longitudinal: float
    lateral: float
    variation: float
    period_s: float
    phi_mean: tuple[float, float]
    phi_std: tuple[float, float]


def candidate_periods(duration_s: float, block_s: float) -> np.ndarray:
    """Periods [s] the periodogram scans: 4 blocks up to ¾ of the run, 80 log-spaced values."""
    lo = 4.0 * block_s
    hi = max(0.75 * duration_s, 1.01 * lo)
    return np.geomspace(lo, hi, 80)


def _sinusoid_fits(series: SlipSeries, w: np.ndarray, periods: np.ndarray, n_robots: int) -> tuple[np.ndarray, ...]:
    """Weighted fits of k = m + a cos + b sin per robot and channel at each period [s], by the
    normal equations: (explained weighted sum of squares (periods,), means and amplitudes
    (periods, robots, 2))."""
    phase = 2.0 * np.pi * series.t[:, None] / periods[None, :]
    basis = np.stack([np.ones_like(phase), np.cos(phase), np.sin(phase)], axis=2)  # (blocks, periods, 3)
    explained = np.zeros(periods.size)
    means = np.zeros((periods.size, n_robots, 2))
    amps = np.zeros((periods.size, n_robots, 2))
    for j in range(n_robots):
        sel = (series.robot == j) & (w > 0)
        if sel.sum() < 4:
            continue
        b, ws, k = basis[sel], w[sel], series.k[sel]
        gram = np.einsum("n,npa,npb->pab", ws, b, b) + 1e-12 * np.eye(3)
        rhs = np.einsum("n,npa,nc->pac", ws, b, k)
        coef = np.linalg.solve(gram, rhs)  # (periods, 3, 2)
        total = (ws[:, None] * k).sum(axis=0)
        explained += ((coef * rhs).sum(axis=(1, 2)) - (total * total).sum() / ws.sum())
        means[:, j] = coef[:, 0]
        amps[:, j] = np.hypot(coef[:, 1], coef[:, 2])
    return explained, means, amps


def slip_stats(series: SlipSeries, weights: np.ndarray, periods: np.ndarray, n_robots: int, block_s: float) -> SlipStats:
    """The slip fields and φ statistics for block weights ``weights`` (bootstrap counts or ones).

    A block's coefficient is the slip averaged over the block (``block_s`` [s]), which shrinks a
    sinusoid of period P by sinc(block_s / P); the variation is corrected for it."""
    w = series.weight * weights
    total = w.sum()
    mean_k = (w[:, None] * series.k).sum(axis=0) / total
    explained, all_means, all_amps = _sinusoid_fits(series, w, periods, n_robots)
    best = int(np.argmax(explained))
    means, amps = all_means[best], all_amps[best]
    period = float(periods[best])
    if 0 < best < periods.size - 1:  # parabola in log period through the peak and its neighbours
        y0, y1, y2 = explained[best - 1 : best + 2]
        curvature = y0 - 2.0 * y1 + y2
        if curvature < 0.0:
            step = math.log(periods[best + 1] / periods[best])
            period = float(periods[best] * math.exp(step * 0.5 * (y0 - y2) / curvature))
    scale = np.abs(means)
    variation = float((amps * scale).sum() / max((scale * scale).sum(), 1e-300) / np.sinc(block_s / period))
    phi = np.stack([-series.k[:, 0], series.k[:, 1]], axis=1) * series.speed[:, None]
    phi_mean = (w[:, None] * phi).sum(axis=0) / total
    phi_std = np.sqrt((w[:, None] * (phi - phi_mean) ** 2).sum(axis=0) / total)
    return SlipStats(
        float(mean_k[0]), float(mean_k[1]), variation, period,
        (float(phi_mean[0]), float(phi_mean[1])), (float(phi_std[0]), float(phi_std[1])),
    )
