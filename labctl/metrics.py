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


def window_key(w: tuple[float, float]) -> str:
    """``"0-10s"``: the key of window [t0, t1) [s] in ``rms``/``max_abs`` (and metrics.json)."""
    return f"{w[0]:g}-{w[1]:g}s"


def window_label(key: str) -> str:
    """``"0-10s"`` → ``"0–10 s"`` for tables and figures."""
    return key.removesuffix("s").replace("-", "–") + " s"


def run_end_s(log: RunLog) -> float:
    """Where the run's data ends [s]: one tick after its last row (0 for an empty log)."""
    if not log.t.size:
        return 0.0
    return float(log.t[-1]) + float(log.tick_s)


def clip_windows(windows: list[tuple[float, float]], end_s: float, tick_s: float) -> list[tuple[float, float]]:
    """The windows as far as the run covers them: t1 clipped to ``end_s`` [s] (when it falls
    more than half a tick short), windows that start at or after ``end_s`` left out."""
    out = []
    for t0, t1 in windows:
        if t0 >= end_s - 0.5 * tick_s:
            continue
        out.append((t0, t1 if t1 <= end_s + 0.5 * tick_s else round(end_s / tick_s) * tick_s))
    return out


def _settling(t: np.ndarray, err: np.ndarray, band: float, starts: list[float], end: float) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    starts = [t0 for t0 in starts if t0 <= end] or starts[:1]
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
        key = window_key(w)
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
    """Metrics per robot. ``segment_starts[name]`` lists when a follower's formation reference steps.

    Windows are clipped to the run (see :func:`clip_windows`): a 10 s run's [0, 30] s window is
    reported as ``0-10s``, its [20, 30] s window not at all; reference segments that start after
    the run's last row have no settling entry.
    """
    t = log.t
    end = float(t[-1]) if t.size else 0.0
    windows = clip_windows(list(windows), run_end_s(log), float(log.tick_s))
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
