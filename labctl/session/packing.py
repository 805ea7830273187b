"""Ticks as rows of doubles: what the recorder hands its writer process, and back to records.

On the tick path the recorder copies each tick's numbers into one flat ``array('d')`` row
(:func:`pack_tick`, a few µs); the writer process turns a block of rows back into the very
records the session log holds (:func:`unpack_ticks`), so the JSON written is the same as if
the records had been built on the tick. A row's layout is fixed by a :class:`Layout` (the
key order of the frame's poses, of link_up, of the controllers' results and of the applied
commands); a tick whose keys differ starts a new layout, and a tick with anything a row
cannot hold (sender stamps, e-stop requests, extra stops, safety events, an unknown status)
is packed as plain records instead (:class:`Irregular`).

Row of a tick: tick, t [s], now [s], lateness [s], compute [s], has_frame, frame_number,
receive_time [s], capture_time [s] (NaN: unknown), then x, y, θ per frame key, link_up (0/1)
per link key, per result key u (2), e (2), z_hat (2), meas (2), ref (2), status code,
saturated (0/1), and v, ω per applied key. NaN stands for a non-finite value (written null).
Truth rows: tick, t, then x, y, θ and the two disturbances per key.
"""

from __future__ import annotations

import math
from array import array
from typing import Any, NamedTuple

from labctl.session.format import TOPIC_EVENT, TOPIC_FRAME, TOPIC_TICK, TOPIC_TRUTH
from labctl.session.schemas import PoseFrame, RobotTick, SafetyEvent, SimTruth, Tick

STATUSES = ("ok", "out_of_view", "singular", "no_data")
STATUS_CODE = {s: float(i) for i, s in enumerate(STATUSES)}
HEAD = 9
PER_POSE = 3
PER_RESULT = 12
PER_APPLIED = 2
PER_TRUTH = 5


class Layout(NamedTuple):
    """Key order of a block of tick rows."""

    frame: tuple[str, ...]
    link: tuple[str, ...]
    results: tuple[str, ...]
    applied: tuple[str, ...]

    @property
    def width(self) -> int:
        return (HEAD + PER_POSE * len(self.frame) + len(self.link) + PER_RESULT * len(self.results)
                + PER_APPLIED * len(self.applied))


def layout_of(s: Any, previous: Layout | None) -> Layout:
    """The layout a sample's row needs (the previous frame keys when it has no frame)."""
    frame = previous.frame if previous is not None else ()
    if s.frame is not None:
        frame = tuple(s.frame.poses)
    out = s.out
    return Layout(frame, tuple(s.link_up), tuple(out.results), tuple(out.applied))


class Irregular(ValueError):
    """A sample holds what a row cannot (stamps, requests, extra stops, events, an unknown status)."""


def pack_tick(row: array, s: Any, layout: Layout) -> bool:
    """Append a sample's row; False (nothing appended) when its keys are not ``layout``'s.

    Raises :class:`Irregular` (nothing appended) for a sample a row cannot hold."""
    out = s.out
    f = s.frame
    if s.requests or s.extra_stops or out.events:
        raise Irregular("requests, extra stops or events")
    if f is None:
        nan = math.nan
        vals = [s.tick, s.time_s, s.now, s.lateness_s, s.compute_s, 0.0, nan, nan, nan]
        vals += [nan] * (PER_POSE * len(layout.frame))
    else:
        if f.stamps or f.capture_on_daemon_clock:
            raise Irregular("sender stamps")
        poses = f.poses
        if tuple(poses) != layout.frame:
            return False
        ct = f.capture_time
        vals = [s.tick, s.time_s, s.now, s.lateness_s, s.compute_s, 1.0, f.frame_number, f.receive_time,
                math.nan if ct is None else ct]
        xyt = getattr(poses, "xyt", None)
        if xyt is not None:  # an array frame (PoseArray): its present rows whole
            vals += xyt[poses.present].ravel().tolist()
        else:
            for p in poses.values():
                vals += (p[0], p[1], p[2])
    link_up, results, applied = s.link_up, out.results, out.applied
    if tuple(link_up) != layout.link or tuple(results) != layout.results or tuple(applied) != layout.applied:
        return False
    vals += link_up.values()
    if getattr(results, "arrays", None) is not None and getattr(applied, "v", None) is not None:
        row.extend(vals)
        row.extend(_array_tick_values(results, applied))
        return True
    code = STATUS_CODE
    for res in results.values():
        o = res.output
        u, e, z, m, r = o.u, o.e, o.z_hat, res.measurement, o.reference
        status = code.get(o.status)
        if status is None:
            raise Irregular(f"status {o.status!r}")
        vals += (u[0], u[1], e[0], e[1], z[0], z[1], m[0], m[1], r[0], r[1], status, res.saturated)
    for a in applied.values():
        vals += (a[0], a[1])
    row.extend(vals)
    return True


def _array_tick_values(results: Any, applied: Any) -> list[float]:
    """The result and applied part of a row from an array tick's views (tick_views.Results /
    Applied: the same numbers, in the same order, as their per-robot objects)."""
    import numpy as np

    from labctl.core.formation_array import STATUS_CODES as ARRAY_STATUSES

    a = results.arrays
    done = np.flatnonzero(results.mask)
    code = np.array([STATUS_CODE[s] for s in ARRAY_STATUSES])
    table = np.column_stack((a.u0, a.u1, a.e0, a.e1, a.z0, a.z1, a.meas0, a.meas1, a.ref0, a.ref1,
                             code[a.status], a.sat))[done]
    moved = np.flatnonzero(applied.mask)
    return table.ravel().tolist() + np.column_stack((applied.v, applied.w))[moved].ravel().tolist()


def pack_truth(row: array, tick: int, t: float, keys: tuple[str, ...], poses: Any, disturbances: Any) -> None:
    """Append a truth row: tick, t, then per key x, y, θ [m, m, rad] and the disturbance pair."""
    vals = [tick, t]
    for n in keys:
        p, d = poses[n], disturbances[n]
        vals += (p[0], p[1], p[2], d[0], d[1])
    row.extend(vals)


def _f(v: float) -> float | None:
    return v if math.isfinite(v) else None


def unpack_ticks(data: bytes, layout: Layout) -> list[tuple[str, int, float, dict]]:
    """The records (topic, tick, t, payload) of a block of tick rows, in order."""
    rows = memoryview(data).cast("d")
    width = layout.width
    out: list[tuple[str, int, float, dict]] = []
    nf, nl = len(layout.frame), len(layout.link)
    for i in range(0, len(rows), width):
        v = rows[i:i + width].tolist()
        tick, t = int(v[0]), v[1]
        if v[5]:
            j = HEAD
            out.append((TOPIC_FRAME, tick, t, PoseFrame(
                tick=tick, frame_number=int(v[6]), receive_time=v[7], capture_time=_f(v[8]),
                poses={b: (v[j + 3 * k], v[j + 3 * k + 1], v[j + 3 * k + 2]) for k, b in enumerate(layout.frame)},
            )))
        j = HEAD + PER_POSE * nf
        link_up = {n: bool(v[j + k]) for k, n in enumerate(layout.link)}
        j += nl
        robots = {}
        for n in layout.results:
            robots[n] = RobotTick(u=(v[j], v[j + 1]), e=(v[j + 2], v[j + 3]), z_hat=(v[j + 4], v[j + 5]),
                                  meas=(v[j + 6], v[j + 7]), ref=(v[j + 8], v[j + 9]),
                                  status=STATUSES[int(v[j + 10])], sat=bool(v[j + 11]))
            j += PER_RESULT
        applied = {}
        for n in layout.applied:
            applied[n] = (v[j], v[j + 1])
            j += PER_APPLIED
        out.append((TOPIC_TICK, tick, t, Tick(
            tick=tick, t=t, now=v[2], lateness=_f(v[3]), compute=_f(v[4]), link_up=link_up, requests=[],
            extra_stops={}, applied=applied, robots=robots,
        )))
    return out


def unpack_truths(data: bytes, keys: tuple[str, ...]) -> list[tuple[str, int, float, dict]]:
    """The truth records of a block of truth rows, in order."""
    rows = memoryview(data).cast("d")
    width = 2 + PER_TRUTH * len(keys)
    out = []
    for i in range(0, len(rows), width):
        v = rows[i:i + width].tolist()
        tick = int(v[0])
        poses, dist = {}, {}
        for k, n in enumerate(keys):
            j = 2 + PER_TRUTH * k
            poses[n] = (v[j], v[j + 1], v[j + 2])
            dist[n] = (v[j + 3], v[j + 4])
        out.append((TOPIC_TRUTH, tick, v[1], SimTruth(tick=tick, poses=poses, disturbances=dist)))
    return out


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def sample_records(records: list[tuple], s) -> None:
    """Append a telemetry sample's records (frame, tick, events) as plain dicts and tuples (what
    marshal packs): the recorder's way for ticks whose rows do not pack (:class:`Irregular`)."""
    out = s.out
    frame = s.frame
    if frame is not None:
        record = PoseFrame(
            tick=s.tick,
            frame_number=frame.frame_number,
            receive_time=frame.receive_time,
            capture_time=frame.capture_time,
            poses={b: (p[0], p[1], p[2]) for b, p in frame.poses.items()},
        )
        if frame.stamps:  # per-body sender stamps [counter, capture s or null, receive s]
            record["stamps"] = {b: (st[0], st[1], st[2]) for b, st in frame.stamps.items()}
        if frame.capture_on_daemon_clock:
            record["capture_on_daemon_clock"] = True
        records.append((TOPIC_FRAME, s.tick, s.time_s, record))
    robots = {}
    for name, res in out.results.items():
        o = res.output
        robots[name] = RobotTick(u=tuple(o.u), e=tuple(o.e), z_hat=tuple(o.z_hat), meas=tuple(res.measurement),
                                 ref=tuple(o.reference), status=o.status, sat=res.saturated)
    records.append((TOPIC_TICK, s.tick, s.time_s, Tick(
        tick=s.tick,
        t=s.time_s,
        now=s.now,
        lateness=_finite(s.lateness_s),
        compute=_finite(s.compute_s),
        link_up=dict(s.link_up),
        requests=[(r[0], r[1]) for r in s.requests],
        extra_stops=dict(s.extra_stops or {}),
        applied={n: (u[0], u[1]) for n, u in out.applied.items()},
        robots=robots,
    )))
    for e in out.events:
        records.append((TOPIC_EVENT, s.tick, s.time_s, SafetyEvent(
            tick=e.tick, time_s=e.time_s, kind=e.kind, robot=e.robot, reason=e.reason,
        )))
