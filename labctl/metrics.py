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


class _Signal:
    """One error signal's running metrics, fed block by block in time order.

    Per raw window [t0, t1): sum of e², count and max |e| over the finite samples; per
    reference segment [starts[i], starts[i+1]) (the last one open-ended): whether any sample
    was outside the band (NaN counts as outside), whether the latest one was, and the time of
    the first sample after the latest outside one.
    """

    def __init__(self, name: str, unit: str, windows: list[tuple[float, float]], band: float,
                 starts: list[float]) -> None:
        self.name, self.unit, self.band = name, unit, band
        self.windows = windows
        self.sum_sq = [0.0] * len(windows)
        self.count = [0] * len(windows)
        self.max_abs = [-math.inf] * len(windows)
        self.starts = starts
        self.bounds = starts[1:] + [math.inf]
        self.seen = [0] * len(starts)
        self.outside = [False] * len(starts)
        self.last_outside = [False] * len(starts)
        self.settle_t: list[float | None] = [None] * len(starts)

    def update(self, t: np.ndarray, err: np.ndarray) -> None:
        finite = np.isfinite(err)
        for k, (w0, w1) in enumerate(self.windows):
            x = err[(t >= w0) & (t < w1) & finite]
            if x.size:
                self.sum_sq[k] += float(np.sum(x**2))
                self.count[k] += int(x.size)
                self.max_abs[k] = max(self.max_abs[k], float(np.max(np.abs(x))))
        for k, (t0, t1) in enumerate(zip(self.starts, self.bounds)):
            sel = (t >= t0) & (t < t1)
            seg_t, seg_e = t[sel], np.abs(err[sel])
            if not seg_t.size:
                continue
            self.seen[k] += int(seg_t.size)
            outside = np.flatnonzero(~(seg_e <= self.band))
            if outside.size:
                self.outside[k] = True
                self.last_outside[k] = bool(outside[-1] == seg_t.size - 1)
                self.settle_t[k] = None if self.last_outside[k] else float(seg_t[outside[-1] + 1])
            elif self.last_outside[k]:
                self.last_outside[k] = False
                self.settle_t[k] = float(seg_t[0])

    def result(self, end: float, end_s: float, tick_s: float) -> SignalMetrics:
        """The metrics of the run so far: windows clipped to ``end_s`` [s], segments that start
        after the last sample ``end`` [s] left out (see :func:`compute_metrics`)."""
        rms, mx = {}, {}
        for k, w in enumerate(self.windows):
            clipped = clip_windows([w], end_s, tick_s)
            if not clipped:
                continue
            key = window_key(clipped[0])
            n = self.count[k]
            rms[key] = math.sqrt(self.sum_sq[k] / n) if n else math.nan
            mx[key] = self.max_abs[k] if n else math.nan
        settling: dict[str, float | None] = {}
        kept = [k for k, t0 in enumerate(self.starts) if t0 <= end] or [0][:len(self.starts)]
        for k in kept:
            t0 = self.starts[k]
            if not self.seen[k] or self.last_outside[k]:
                value = None
            elif not self.outside[k]:
                value = 0.0
            else:
                value = float(self.settle_t[k] - t0)  # type: ignore[operator]
            settling[f"from {t0:g}s"] = value
        return SignalMetrics(self.name, self.unit, rms, mx, settling)


class RunMetrics:
    """Metrics of a run computed as it goes: feed ``update(t, error)`` blocks of rows in time
    order (t [s], error [tick, robot, 2] in ``names`` order); ``result()`` at any point.
    Memory: a few numbers per window and segment, whatever the run's length."""

    def __init__(self, names: list[str], leader_of: dict[str, str | None], tick_s: float,
                 windows: list[tuple[float, float]], position_band_m: float, distance_band_m: float,
                 angle_band_rad: float, segment_starts: dict[str, list[float]] | None = None) -> None:
        self.names, self.leader_of, self.tick_s = list(names), dict(leader_of), float(tick_s)
        self.end: float | None = None
        self.signals: list[list[_Signal]] = []
        for name in self.names:
            if self.leader_of[name] is None:
                self.signals.append([_Signal("position", "m", list(windows), position_band_m, [0.0])])
                continue
            starts = list((segment_starts or {}).get(name, [0.0]))
            self.signals.append([_Signal("distance", "m", list(windows), distance_band_m, starts),
                                 _Signal("angle", "rad", list(windows), angle_band_rad, starts)])

    def update(self, t: np.ndarray, error: np.ndarray) -> None:
        if not t.size:
            return
        self.end = float(t[-1])
        for i, signals in enumerate(self.signals):
            e = error[:, i, :]
            if self.leader_of[self.names[i]] is None:
                signals[0].update(t, np.hypot(e[:, 0], e[:, 1]))
            else:
                signals[0].update(t, e[:, 0])
                signals[1].update(t, e[:, 1])

    def result(self) -> list[RobotMetrics]:
        end = 0.0 if self.end is None else self.end
        end_s = 0.0 if self.end is None else self.end + self.tick_s
        out = []
        for name, signals in zip(self.names, self.signals):
            leader = self.leader_of[name]
            role = "leader" if leader is None else "follower"
            out.append(RobotMetrics(name, role, leader, [s.result(end, end_s, self.tick_s) for s in signals]))
        return out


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
    the run's last row have no settling entry. Computed over the log in blocks
    (:meth:`RunLog.blocks`) by :class:`RunMetrics`: memory independent of the run's length.
    """
    acc = RunMetrics(log.names, log.leader_of, log.tick_s, list(windows), position_band_m, distance_band_m,
                     angle_band_rad, segment_starts)
    for block in log.blocks():
        acc.update(block.t, block.error)
    return acc.result()


def metrics_to_json(metrics: list[RobotMetrics]) -> list[dict]:
    return [asdict(m) for m in metrics]


def profile_metrics(log: RunLog, profile) -> list[RobotMetrics]:
    """Metrics with the windows and bands the profile asks for."""
    spec = profile.metrics
    starts = {r.name: sorted({s.from_s for s in r.formation}) for r in profile.robots if r.formation}
    return compute_metrics(
        log, list(spec.windows_s), spec.position_band_m, spec.distance_band_m, spec.angle_band_rad, starts
    )


EFFORT_KEYS = ("omega_rms", "dv_rms", "domega_rms")
"""Control effort per robot: ω RMS [rad/s], RMS of the per-tick change of v [m/s] and of ω [rad/s]."""


def command_effort(log: RunLog) -> dict[str, dict[str, float]]:
    """Per robot, the applied command's effort (:data:`EFFORT_KEYS`) over the whole run, computed
    block by block (memory independent of the run's length); a tick without a command counts as 0."""
    n = len(log.names)
    sums = np.zeros((n, 3))
    count, steps = 0, 0
    previous: np.ndarray | None = None
    for block in log.blocks():
        cmd = np.nan_to_num(block.command)
        if not cmd.shape[0]:
            continue
        joined = cmd if previous is None else np.concatenate([previous[None], cmd])
        step = np.diff(joined, axis=0)
        sums[:, 0] += np.sum(cmd[:, :, 1] ** 2, axis=0)
        sums[:, 1] += np.sum(step[:, :, 0] ** 2, axis=0)
        sums[:, 2] += np.sum(step[:, :, 1] ** 2, axis=0)
        count += cmd.shape[0]
        steps += step.shape[0]
        previous = cmd[-1].copy()
    out = {}
    for i, name in enumerate(log.names):
        out[name] = {
            "omega_rms": float(np.sqrt(sums[i, 0] / count)) if count else 0.0,
            "dv_rms": float(np.sqrt(sums[i, 1] / steps)) if steps else 0.0,
            "domega_rms": float(np.sqrt(sums[i, 2] / steps)) if steps else 0.0,
        }
    return out


def effort_ratio(candidate: dict[str, float], base: dict[str, float]) -> dict[str, float]:
    """One robot's effort against a base run's: ``omega`` (ω RMS ratio), ``step`` (the RMS over v and
    ω of the per-tick change ratios) and ``effort``, the larger of the two (1.0: the base's effort)."""
    ratio = {k: _ratio(candidate[k], base[k]) for k in EFFORT_KEYS}
    step = math.sqrt(0.5 * (ratio["dv_rms"] ** 2 + ratio["domega_rms"] ** 2))
    return {"omega": ratio["omega_rms"], "step": step, "effort": max(ratio["omega_rms"], step)}


def _ratio(value: float, base: float) -> float:
    if base > 0.0:
        return value / base
    return 1.0 if value <= 0.0 else math.inf


def run_is_bounded(log: RunLog) -> bool:
    """True when every recorded error is finite and below 10 (m or rad): the run did not diverge."""
    any_finite = False
    for block in log.blocks():  # one block at a time: flat memory for runs of any length
        e = block.error
        finite = e[np.isfinite(e)]
        any_finite |= bool(finite.size)
        if not np.all(np.abs(finite) < 10.0):
            return False
    return any_finite
