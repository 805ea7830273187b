"""The identification of a run: search over (τ, delay), the scale and slip at the optimum, and
95 % confidence intervals from a moving-block bootstrap over time segments.

Search: for every delay 0..max_delay a log-spaced grid of τ, refined around that delay's best τ;
the estimate is the grid minimum of the cost (labctl.identification.fit) with a parabola in
log τ through it and its neighbours. Bootstrap: the run's time segments (default 400 ticks =
2 s at 5 ms ticks, the heading fit's unit, longer than the loop's correlation) are drawn
with replacement, the same draw for every robot, and every stored candidate's cost is
re-weighted: each replicate re-chooses delay and τ (and so the CI of τ includes the delay's
uncertainty) without re-running the model. The slip statistics are re-weighted at the estimate.

Delay and lag trade against each other (one tick of delay for about h of τ) where the commands
have little power near the Nyquist frequency, as in a smooth closed-loop run: their sum
``loop_lag_s`` = delay·h + τ is then pinned down while each alone is not, and the CIs say so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labctl.identification.fit import BlockFit, BlockFitter, IdentificationError, RunData, cost
from labctl.identification.slip import SlipSeries, SlipStats, candidate_periods, slip_stats

COARSE_TAUS_S = (0.0,) + tuple(float(t) for t in np.geomspace(0.001, 0.25, 37))
"""The τ grid [s] every delay is scanned on (0 = no lag; then 1 ms to 250 ms, 16 % apart)."""

FINE_SPAN = np.geomspace(0.7, 1.43, 13)
"""The refinement around a delay's best grid τ (×0.7 … ×1.43, 6 % apart)."""


SCALE_REFIT = 0.002
"""When wheels saturate, the search is repeated at the identified scale if it is this far from 1 (0.2 %)."""


@dataclass(frozen=True)
class Estimate:
    """A parameter: value, 95 % CI [low, high], unit; ``identifiable`` False when the data do not
    determine it (then ``value`` is what the plant section gets: the session's own value or 0)."""

    name: str
    value: float
    low: float
    high: float
    unit: str
    identifiable: bool = True


@dataclass(frozen=True)
class Identification:
    estimates: dict[str, Estimate]
    segments: int
    segment_s: float
    replicates: int
    ci_method: str

    def value(self, name: str) -> float:
        return self.estimates[name].value


@dataclass
class _Candidates:
    """The stored fits of one delay: τ values (sorted) and the per-segment sums as matrices (τ, segments)."""

    taus: list[float]
    fits: list[BlockFit]

    def matrices(self) -> tuple[np.ndarray, ...]:
        return tuple(np.stack([getattr(f, k) for f in self.fits]) for k in ("sxx", "sxy", "syy", "rss_p"))


def _costs(mats: tuple[np.ndarray, ...], fit: BlockFit, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cost and scale of every candidate for weights (replicates, segments): arrays (replicates, τ)."""
    sxx, sxy, syy, rss_p = mats
    wxx, wxy, wyy, wrp = (weights @ m.T for m in (sxx, sxy, syy, rss_p))
    s = wxy / np.where(wxx > 0, wxx, np.inf)
    rss_theta = np.maximum(wyy - s * wxy, 1e-300)
    share = weights.sum(axis=1, keepdims=True) / weights.shape[1]
    j = share * (fit.heading_n * np.log(rss_theta) + fit.position_n * np.log(np.maximum(wrp, 1e-300)))
    return j, s


def _parabola_min(taus: list[float], j: np.ndarray) -> tuple[float, float]:
    """(τ, cost) at the minimum: a parabola in log τ through the grid minimum and its neighbours."""
    i = int(np.argmin(j))
    if i == 0 or i == len(taus) - 1 or taus[i - 1] <= 0.0:
        return taus[i], float(j[i])
    x1 = math.log(taus[i])
    u0, u2 = math.log(taus[i - 1]) - x1, math.log(taus[i + 1]) - x1
    y0, y2 = float(j[i - 1] - j[i]), float(j[i + 1] - j[i])
    det = u0 * u0 * u2 - u2 * u2 * u0
    a = (y0 * u2 - y2 * u0) / det  # y − y_i = a u² + b u, u = log τ − log τ_i
    b = (u0 * u0 * y2 - u2 * u2 * y0) / det
    if a <= 0.0:
        return taus[i], float(j[i])
    u = min(max(-b / (2.0 * a), u0), u2)
    return math.exp(x1 + u), float(j[i] + a * u * u + b * u)


def _search(fitter: BlockFitter, max_delay: int, scale: float) -> list[_Candidates]:
    out = []
    for delay in range(max_delay + 1):
        coarse = {t: fitter.fit(t, delay, scale) for t in COARSE_TAUS_S}
        best = min(coarse, key=lambda t: cost(coarse[t])[0])
        centre = best if best > 0.0 else COARSE_TAUS_S[1]
        fine = {float(t): fitter.fit(float(t), delay, scale) for t in centre * FINE_SPAN if t not in coarse}
        merged = {**coarse, **fine}
        taus = sorted(merged)
        out.append(_Candidates(taus, [merged[t] for t in taus]))
    return out


def _choose(groups: list[_Candidates], mats: list[tuple[np.ndarray, ...]], weights: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per replicate row of ``weights``: delay, τ [s], scale and the residuals' std (position [m], heading [rad])."""
    reps = weights.shape[0]
    best_j = np.full(reps, np.inf)
    delay, tau, scale = np.zeros(reps, dtype=int), np.zeros(reps), np.zeros(reps)
    rss = np.zeros((reps, 2))
    for d, (group, m) in enumerate(zip(groups, mats)):
        j, s = _costs(m, group.fits[0], weights)
        for r in range(reps):
            t, jr = _parabola_min(group.taus, j[r])
            if jr < best_j[r]:
                i = int(np.argmin(j[r]))
                best_j[r], delay[r], tau[r], scale[r] = jr, d, t, s[r, i]
                w = weights[r]
                _, sxy, syy, rp = (mm[i] for mm in m)
                rss[r] = ((w @ rp) / (w.sum() / w.size * group.fits[i].position_n),
                          (w @ syy - s[r, i] * (w @ sxy)) / (w.sum() / w.size * group.fits[i].heading_n))
    return delay, tau, scale, np.sqrt(np.maximum(rss, 0.0))


def _segment_weights(time_segment: np.ndarray, n_segments: int, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """Bootstrap weights (replicates, used segments): how often each time segment was drawn."""
    draws = rng.integers(0, n_segments, size=(replicates, n_segments))
    counts = np.stack([np.bincount(d, minlength=n_segments) for d in draws])
    return counts[:, time_segment].astype(float)


def identify(
    data: RunData,
    block_ticks: int = 100,
    segment_ticks: int = 400,
    max_delay: int = 8,
    replicates: int = 200,
    seed: int = 0,
    slip_prior: tuple[float, float] = (0.0, 6.0),
) -> Identification:
    """Identify motor lag, delay, scale, noise and slip of a run; ``slip_prior`` (variation,
    period [s]) is written where the data do not determine them."""
    fitter = BlockFitter(data, block_ticks, segment_ticks)
    time_segment, _ = fitter.segment_index()
    if time_segment.size < 4:
        raise IdentificationError(
            f"only {time_segment.size} segments of {segment_ticks} ticks where a robot moves: expected at least 4"
        )
    ones = np.ones((1, time_segment.size))
    scale = 1.0
    for _ in range(2):
        groups = _search(fitter, max_delay, scale)
        mats = [g.matrices() for g in groups]
        d_hat, t_hat, s_hat, noise = (a[0] for a in _choose(groups, mats, ones))
        targets = np.abs(data.command[..., 0]) + 0.5 * data.wheels.base * np.abs(data.command[..., 1])
        clamped = (targets * max(s_hat, scale) / data.wheels.radius > data.wheels.speed_max).any()
        if not clamped or abs(s_hat / scale - 1.0) < SCALE_REFIT:
            break
        scale = float(s_hat)  # wheels saturate: the clamp depends on the scale, refit at this one
    at = fitter.fit(float(t_hat), int(d_hat), scale)
    s_at = cost(at)[1]
    h = data.wheels.h
    time_block, robot, seg = fitter.block_index()
    series = SlipSeries(
        t=(time_block + 0.5) * block_ticks * h,
        robot=robot,
        k=np.stack([1.0 - at.c[:, 0] * scale / s_at, at.c[:, 1] * scale / s_at], axis=1),
        speed=at.travel_m * s_at / scale / (block_ticks * h),
        weight=at.travel_m,
    )
    if d_hat == max_delay:
        raise IdentificationError(f"the best delay is the largest searched ({max_delay} ticks): raise max_delay (labctl identify --max-delay)")
    duration = fitter.m * h
    periods = candidate_periods(duration, block_ticks * h)
    n_robots = data.command.shape[1]
    point_slip = slip_stats(series, np.ones(seg.size), periods, n_robots, block_ticks * h)
    rng = np.random.default_rng(seed)
    weights = _segment_weights(time_segment, fitter.n_segments, replicates, rng)
    b_delay, b_tau, b_scale, b_noise = _choose(groups, mats, weights)
    b_slip = [slip_stats(series, w[seg], periods, n_robots, block_ticks * h) for w in weights]
    return _summarise(
        (float(t_hat), int(d_hat), float(s_at), noise), (b_tau, b_delay, b_scale, b_noise),
        point_slip, b_slip, slip_prior, time_segment.size, segment_ticks * h, replicates, h,
    )


def _ci(samples: np.ndarray) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [2.5, 97.5])
    return float(lo), float(hi)


def _summarise(point, boot, slip: SlipStats, b_slip: list[SlipStats], prior, segments, segment_s, replicates, h) -> Identification:
    tau, delay, scale, noise = point
    b_tau, b_delay, b_scale, b_noise = boot
    est: dict[str, Estimate] = {}

    def add(name, value, samples, unit, identifiable=True):
        lo, hi = _ci(np.asarray(samples, dtype=float))
        est[name] = Estimate(name, float(value), lo, hi, unit, identifiable)

    add("motor_time_constant_s", tau, b_tau, "s")
    add("command_delay_ticks", delay, b_delay, "ticks")
    add("wheel_speed_scale", scale, b_scale, "-")
    add("loop_lag_s", delay * h + tau, b_delay * h + b_tau, "s")  # delay·h + τ: what a short run pins down best
    add("position_noise_m", noise[0], b_noise[:, 0], "m")
    add("heading_noise_rad", noise[1], b_noise[:, 1], "rad")
    add("slip.longitudinal", slip.longitudinal, [b.longitudinal for b in b_slip], "-")
    add("slip.lateral", slip.lateral, [b.lateral for b in b_slip], "-")
    slipping = any(est[k].low > 0.0 or est[k].high < 0.0 for k in ("slip.longitudinal", "slip.lateral"))
    variation = [b.variation for b in b_slip]
    varies = slipping and _ci(np.asarray(variation))[0] > 0.5 * slip.variation
    add("slip.variation", slip.variation if varies else prior[0], variation, "-", varies)
    add("slip.period_s", slip.period_s if varies else prior[1], [b.period_s for b in b_slip], "s", varies)
    add("phi.along_mean", slip.phi_mean[0], [b.phi_mean[0] for b in b_slip], "m/s")
    add("phi.side_mean", slip.phi_mean[1], [b.phi_mean[1] for b in b_slip], "m/s")
    add("phi.along_std", slip.phi_std[0], [b.phi_std[0] for b in b_slip], "m/s")
    add("phi.side_std", slip.phi_std[1], [b.phi_std[1] for b in b_slip], "m/s")
    method = f"block bootstrap over {segment_s:g} s time segments ({replicates} replicates, all robots drawn together)"
    return Identification(est, segments, segment_s, replicates, method)
