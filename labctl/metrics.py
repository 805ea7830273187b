"""Error metrics of a run: RMS and max over time windows [t0, t1), settling times.

Leader: position error |χ − χ*| [m]. Followers: distance error d − d* [m] and angle error
α − α* [rad]. Settling time of a signal for a reference segment starting at t₀: the time
after t₀ from which |error| stays within its band until the segment ends (None if it never
settles within the segment).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from labctl.runlog import RunLog


@dataclass(frozen=True)
class SignalMetrics:
    """One error signal: per-window RMS and max |e| (units of the signal), settling per segment [s]."""

    signal: str
    unit: str
    rms: dict[str, float]
    max_abs: dict[str, float]
    settling_s: dict[str, float | None]


@dataclass(frozen=True)
class RobotMetrics:
    robot: str
    role: str
    leader: str | None
    signals: list[SignalMetrics]


def _window_key(w: tuple[float, float]) -> str:
    return f"{w[0]:g}-{w[1]:g}s"


def _settling(t: np.ndarray, err: np.ndarray, band: float, starts: list[float], end: float) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    bounds = starts[1:] + [end + 1e-9]
    for t0, t1 in zip(starts, bounds):
        sel = (t >= t0) & (t < t1)
        seg_t, seg_e = t[sel], np.abs(err[sel])
        key = f"from {t0:g}s"
        if seg_t.size == 0:
            out[key] = None
            continue
        outside = np.flatnonzero(~(seg_e <= band))
        if outside.size == 0:
            out[key] = 0.0
        elif outside[-1] == seg_t.size - 1:
            out[key] = None
        else:
            out[key] = float(seg_t[outside[-1] + 1] - t0)
    return out


def _signal(name, unit, t, err, windows, band, starts, end) -> SignalMetrics:
    rms, mx = {}, {}
    for w in windows:
        sel = (t >= w[0]) & (t < w[1]) & np.isfinite(err)
        key = _window_key(w)
        rms[key] = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else math.nan
        mx[key] = float(np.max(np.abs(err[sel]))) if sel.any() else math.nan
    return SignalMetrics(name, unit, rms, mx, _settling(t, err, band, starts, end))


def compute_metrics(
    log: RunLog,
    windows: list[tuple[float, float]],
    position_band_m: float,
    distance_band_m: float,
    angle_band_rad: float,
    segment_starts: dict[str, list[float]] | None = None,
) -> list[RobotMetrics]:
    """Metrics per robot. ``segment_starts[name]`` lists when a follower's formation reference steps."""
    t = log.t
    end = float(t[-1]) if t.size else 0.0
    out = []
    for i, name in enumerate(log.names):
        leader = log.leader_of[name]
        e = log.error[:, i, :]
        if leader is None:
            pos = np.hypot(e[:, 0], e[:, 1])
            signals = [_signal("position", "m", t, pos, windows, position_band_m, [0.0], end)]
            out.append(RobotMetrics(name, "leader", None, signals))
            continue
        starts = (segment_starts or {}).get(name, [0.0])
        signals = [
            _signal("distance", "m", t, e[:, 0], windows, distance_band_m, starts, end),
            _signal("angle", "rad", t, e[:, 1], windows, angle_band_rad, starts, end),
        ]
        out.append(RobotMetrics(name, "follower", leader, signals))
    return out


def metrics_to_json(metrics: list[RobotMetrics]) -> list[dict]:
    return [asdict(m) for m in metrics]


def profile_metrics(log: RunLog, profile) -> list[RobotMetrics]:
    """Metrics with the windows and bands the profile asks for."""
    spec = profile.metrics
    starts = {r.name: sorted({s.from_s for s in r.formation}) for r in profile.robots if r.formation}
    return compute_metrics(
        log, list(spec.windows_s), spec.position_band_m, spec.distance_band_m, spec.angle_band_rad, starts
    )
