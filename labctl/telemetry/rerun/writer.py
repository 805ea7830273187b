"""Rows, events and fault totals → an explicit ``rr.RecordingStream`` (used by the live writer
process and by replay), and the replay of a recorded RunLog with the live entity paths."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any, Callable, Iterable, Optional, Sequence

import numpy as np

from labctl.runlog import RunLog
from labctl.telemetry.rerun.blueprint import make_blueprint
from labctl.telemetry.rerun.layout import (
    C_TICK,
    C_TIME,
    C_WALL,
    R_R0,
    R_R1,
    R_TH,
    R_X,
    R_Y,
    PALETTE_NAMES,
    FaultSample,
    RunLayout,
    event_tuple,
    rows_from_runlog,
)
from labctl.telemetry.rerun.series import SERIES, series_groups, series_values

if TYPE_CHECKING:
    import rerun as rr

    from labctl.profile import Profile
    from labctl.runtime.safety import SafetyEvent

EVENT_LEVELS = {"estop": "ERROR", "stop": "WARN", "reject": "WARN", "resume": "INFO", "clear": "INFO"}

FAULTS = "faults"
"""The entity of the fault totals: one instance per key, in order of first appearance."""


class RerunWriter:
    """Writes rows and events to an explicit ``rr.RecordingStream`` with a handful of calls.

    A block of rows becomes one chunk per entity, and three entities carry the rows whatever
    the robot count (a live viewer takes in a few chunks per frame, :mod:`.series`):
    ``series`` (every scalar series an instance, one Arrow record batch per block; NaN where
    not finite), ``arena/robots`` (Points2D: every robot's axle midpoint and front point χ,
    the leader's χ*; Arrows2D: follower χ → leader χ) and ``arena/trails`` (a line strip per
    robot). Trails are logged every ``trail_every`` ticks (by tick index, so live and replay
    agree) with the last ``trail_points`` sampled front points (``trail_every · trail_points ·
    h`` seconds of path: 10 s at 5 ms). ``every``: only ticks k with k mod every = 0 are
    written (a live viewer's rate; events and fault totals are always written).
    """

    def __init__(self, stream: "rr.RecordingStream", layout: RunLayout, trail_every: int = 20,
                 trail_points: int = 100, every: int = 1) -> None:
        import pyarrow as pa

        self.stream = stream
        self.layout = layout
        self.groups = series_groups(layout)
        self.every = max(int(every), 1)
        self.trail_every = self.every * max(int(round(trail_every / self.every)), 1)
        self._pa = pa
        self._fields: dict[str, Any] = {}
        self._index_fields = [
            pa.field("tick", pa.int64(), metadata={b"rerun:kind": b"index", b"rerun:index_name": b"tick"}),
            pa.field("control_time", pa.duration("ns"),
                     metadata={b"rerun:kind": b"index", b"rerun:index_name": b"control_time"}),
        ]
        self._wall_field = pa.field("wall_time", pa.timestamp("ns"),
                                    metadata={b"rerun:kind": b"index", b"rerun:index_name": b"wall_time"})
        n = len(layout.names)
        self._last_pose = np.full((n, 3), np.nan)
        self._followers = [i for i, name in enumerate(layout.names) if layout.leader_of[name] is not None]
        self._leaders = [layout.names.index(layout.leader_of[layout.names[i]]) for i in self._followers]
        self._trails = [deque(maxlen=trail_points) for _ in layout.names]
        self._fault_keys: list[str] = []
        self._fault_last: dict[str, float] = {}
        self.rows_written = 0

    # static ----------------------------------------------------------------------------
    def log_static(self) -> None:
        import rerun as rr

        lay, s = self.layout, self.stream
        if lay.geofence is not None:
            (x0, x1), (y0, y1) = lay.geofence
            s.log("arena/geofence", rr.LineStrips2D([[(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]],
                                                    colors=[(200, 60, 60)], radii=[0.004], labels=["geofence"]),
                  static=True)
        s.log("arena/reference", rr.LineStrips2D([lay.reference_path], colors=[(150, 150, 150)], radii=[0.002],
                                                 labels=[f"{lay.root} χ*"]), static=True)
        colors = [lay.color(n) for n in lay.names]
        n = len(lay.names)
        # arena/robots: instances 0…n−1 axle midpoints, n…2n−1 front points χ, 2n the leader's χ*
        s.log("arena/robots", rr.Points2D.from_fields(
            colors=colors + colors + [(120, 120, 120)], radii=[0.06] * n + [0.012] * (n + 1),
            labels=list(lay.names) + [""] * n + ["χ*"], show_labels=True), static=True)
        if self._followers:
            s.log("arena/robots", rr.Arrows2D.from_fields(colors=[(90, 90, 90)] * len(self._followers),
                                                          radii=[0.003] * len(self._followers)), static=True)
        s.log("arena/trails", rr.LineStrips2D.from_fields(colors=colors, radii=[0.003] * n), static=True)
        g = self.groups
        s.log(SERIES, rr.SeriesLines(colors=[c for e in g for c in e.colors], names=[x for e in g for x in e.labels],
                                     widths=[x for e in g for x in e.widths]), static=True)
        edges = [(n, lay.leader_of[n]) for n in lay.names if lay.leader_of[n] is not None]
        s.log("formation_graph", rr.GraphNodes(node_ids=list(lay.names), labels=list(lay.names),
                                               colors=colors), static=True)
        s.log("formation_graph", rr.GraphEdges(edges=edges, graph_type="directed"), static=True)
        followers = ", ".join(f"{n} → {lay.leader_of[n]}" for n in lay.names if lay.leader_of[n])
        key = ", ".join(f"{n} {PALETTE_NAMES[i % len(PALETTE_NAMES)]}" for i, n in enumerate(lay.names))
        s.log("run", rr.TextDocument(
            f"# {lay.profile_name}\n\ncontroller: **{lay.controller}**, tick {lay.tick_s * 1e3:g} ms, "
            f"front point l = {lay.front_point_l:g} m\n\nleader: {lay.root}; follows: {followers or '—'}\n\n"
            f"line colours: {key} (references lighter, bands grey)\n", media_type="text/markdown"), static=True)

    # per batch ---------------------------------------------------------------------------
    def write(self, rows: np.ndarray, events: Iterable[tuple] = (), faults: Sequence[FaultSample] = ()) -> None:
        """Log a block of rows (n × layout.width, ticks ascending), the events among them and the
        fault totals of the ticks that carried them (entity ``faults``, one instance per key)."""
        import rerun as rr

        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != self.layout.width:
            raise ValueError(f"rows must be n x {self.layout.width}, got {rows.shape}")
        events = list(events)
        wall = rows[:, C_WALL]
        wall_of: dict[int, float] = {}  # every tick's, for events and fault totals
        if len(rows) and np.isfinite(wall).all():
            wall_of = dict(zip(rows[:, C_TICK].astype(np.int64).tolist(), wall.tolist()))
        if self.every > 1:
            rows = rows[rows[:, C_TICK].astype(np.int64) % self.every == 0]
        if len(rows):
            ticks = rows[:, C_TICK].astype(np.int64)
            times_ns = np.rint(rows[:, C_TIME] * 1e9).astype(np.int64)
            wall = rows[:, C_WALL]
            wall_ns = np.rint(wall * 1e9).astype(np.int64) if np.isfinite(wall).all() else None
            self._send_scalars(ticks, times_ns, [(SERIES, series_values(self.groups, rows))], wall_ns)
            self._send_arena(rows, ticks, times_ns, wall_ns)
            self.rows_written += len(rows)
        if events:
            ev_ticks = np.array([e[0] for e in events], dtype=np.int64)
            texts = [f"{e[2]} {e[3] or 'all'}: {e[4]}" for e in events]
            levels = [EVENT_LEVELS.get(e[2], "INFO") for e in events]
            self.stream.send_columns("events", self._index(rr, ev_ticks, self._control_s(ev_ticks),
                                                           self._walls(ev_ticks, wall_of)),
                                     rr.TextLog.columns(text=texts, level=levels))
        if faults:
            self._send_faults(rr, faults, wall_of)

    def _control_s(self, ticks: np.ndarray) -> np.ndarray:
        """Control time k·h [s] of ticks k: where an event goes, whatever clock its time_s is on."""
        return ticks * self.layout.tick_s

    @staticmethod
    def _walls(ticks: np.ndarray, wall_of: dict[int, float]) -> Optional[np.ndarray]:
        """Wall-clock times [s] of ticks from the block's rows; None unless all are known."""
        if not wall_of:
            return None
        got = [wall_of.get(int(k)) for k in ticks]
        return None if any(w is None for w in got) else np.array(got, dtype=float)

    def _send_faults(self, rr: Any, faults: Sequence[FaultSample], wall_of: dict[int, float]) -> None:
        """The totals as instances of ``faults`` (a key keeps its instance; a sample without a key
        repeats its last total); the legend names are re-logged when a key appears."""
        keys, last = self._fault_keys, self._fault_last
        known = len(keys)
        values: list[np.ndarray] = []
        for _, _, totals in faults:
            keys.extend(k for k in totals if k not in last and k not in keys)
            last.update((k, float(v)) for k, v in totals.items())
            values.append(np.array([last.get(k, 0.0) for k in keys]))
        if len(keys) > known:
            self.stream.log(FAULTS, rr.SeriesLines(names=list(keys)), static=True)
        ticks = np.array([f[0] for f in faults], dtype=np.int64)
        times_ns = np.rint(self._control_s(ticks) * 1e9).astype(np.int64)
        walls = self._walls(ticks, wall_of)
        if len({len(v) for v in values}) == 1:
            self._send_scalars(ticks, times_ns, [(FAULTS, np.vstack(values))],
                               None if walls is None else np.rint(walls * 1e9).astype(np.int64))
            return
        for j, v in enumerate(values):  # a key appeared within the block: rows of different widths
            self._send_scalars(ticks[j : j + 1], times_ns[j : j + 1], [(FAULTS, v[None, :])],
                               None if walls is None else np.rint(walls[j : j + 1] * 1e9).astype(np.int64))

    @staticmethod
    def _index(rr: Any, ticks: np.ndarray, times_s: np.ndarray, wall_s: Optional[np.ndarray] = None) -> list:
        """Time columns: ``tick`` (k), ``control_time`` (k·h [s]) and, when known, ``wall_time``."""
        ns = np.rint(np.asarray(times_s, dtype=float) * 1e9).astype(np.int64)  # rounded, not truncated
        cols = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("control_time", duration=ns.view("timedelta64[ns]"))]
        if wall_s is not None:
            ns = np.rint(np.asarray(wall_s, dtype=float) * 1e9).astype(np.int64)
            cols.append(rr.TimeColumn("wall_time", timestamp=ns.view("datetime64[ns]")))
        return cols

    def _field(self, path: str) -> Any:
        f = self._fields.get(path)
        if f is None:
            pa = self._pa
            f = pa.field(f"/{path}:Scalars:scalars", pa.list_(pa.float64()), metadata={
                b"rerun:kind": b"data",
                b"rerun:entity_path": f"/{path}".encode(),
                b"rerun:archetype": b"rerun.archetypes.Scalars",
                b"rerun:component": b"Scalars:scalars",
                b"rerun:component_type": b"rerun.components.Scalar",
            })
            self._fields[path] = f
        return f

    def _send_scalars(self, ticks: np.ndarray, times_ns: np.ndarray, cols: list[tuple[str, np.ndarray]],
                      wall_ns: Optional[np.ndarray] = None) -> None:
        """``cols``: (entity, n × k values) of the same rows, in one record batch (Rust splits it
        into one chunk per entity); rows where every value of every entity is NaN are left out."""
        pa = self._pa
        keep = np.zeros(len(ticks), dtype=bool)
        for _, values in cols:
            keep |= ~np.isnan(values).all(axis=1)
        if not keep.any():
            return
        arrays = [pa.array(ticks[keep]), pa.array(times_ns[keep].view("timedelta64[ns]"))]
        index = list(self._index_fields)
        if wall_ns is not None:
            arrays.append(pa.array(wall_ns[keep].view("datetime64[ns]")))
            index.append(self._wall_field)
        for _, values in cols:
            v = values[keep]
            n, k = v.shape
            offsets = pa.array(np.arange(0, n * k + 1, k, dtype=np.int32))
            arrays.append(pa.ListArray.from_arrays(offsets, pa.array(v.ravel())))
        schema = pa.schema(index + [self._field(p) for p, _ in cols])
        self.stream.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=schema))

    def _filled_poses(self, rows: np.ndarray) -> np.ndarray:
        """Poses n × robots × 3, forward-filled over ticks without a fresh pose (NaN before a
        robot's first pose)."""
        lay = self.layout
        bases = np.array([lay.base(name) for name in lay.names])
        pose = rows[:, bases[:, None] + np.array([R_X, R_Y, R_TH])[None, :]]  # n × robots × 3
        ok = ~np.isnan(pose).any(axis=2)
        n = len(rows)
        idx = np.where(ok, np.arange(n)[:, None], -1)
        np.maximum.accumulate(idx, axis=0, out=idx)
        have = idx >= 0
        filled = np.where(have[:, :, None], pose[np.maximum(idx, 0), np.arange(len(bases))[None, :]],
                          self._last_pose[None, :, :])
        if n:
            self._last_pose = filled[-1].copy()
        return filled

    def _send_arena(self, rows: np.ndarray, ticks: np.ndarray, times_ns: np.ndarray,
                    wall_ns: Optional[np.ndarray] = None) -> None:
        """Every robot as an instance: axle midpoints, front points χ, follower → leader arrows,
        trails; ticks before any robot has a pose are left out (a robot without one yet is NaN)."""
        import rerun as rr

        lay, s = self.layout, self.stream

        def index(pick: Any) -> list:
            cols = [rr.TimeColumn("tick", sequence=ticks[pick]),
                    rr.TimeColumn("control_time", duration=times_ns[pick].view("timedelta64[ns]"))]
            if wall_ns is not None:
                cols.append(rr.TimeColumn("wall_time", timestamp=wall_ns[pick].view("datetime64[ns]")))
            return cols

        pose = self._filled_poses(rows)
        robots = len(lay.names)
        front = pose[:, :, :2] + lay.front_point_l * np.stack((np.cos(pose[:, :, 2]), np.sin(pose[:, :, 2])), axis=2)
        seen = np.isfinite(pose[:, :, 0])
        valid = seen.any(axis=1)
        if valid.any():
            m = int(valid.sum())
            b = lay.base(lay.root)
            ref = rows[valid, b + R_R0 : b + R_R1 + 1]  # the leader's χ*(k·h)
            points = np.concatenate((pose[valid, :, :2], front[valid], ref[:, None, :]), axis=1)
            columns = list(rr.Points2D.columns(positions=points.reshape(-1, 2)).partition([2 * robots + 1] * m))
            if self._followers:
                f, ld = front[valid][:, self._followers], front[valid][:, self._leaders]
                k = len(self._followers)
                columns += rr.Arrows2D.columns(origins=f.reshape(-1, 2), vectors=(ld - f).reshape(-1, 2)).partition(
                    [k] * m)
            s.send_columns("arena/robots", index(valid), columns)
        # trails: every trail_every ticks, the last trail_points sampled front points per robot
        at = [j for j in np.flatnonzero(ticks % self.trail_every == 0) if valid[j]]
        if at:
            strips = []
            for j in at:
                for i, trail in enumerate(self._trails):
                    if seen[j, i]:
                        trail.append((float(front[j, i, 0]), float(front[j, i, 1])))
                    strips.append(np.array(trail, dtype=float).reshape(-1, 2))
            s.send_columns("arena/trails", index(np.array(at)),
                           rr.LineStrips2D.columns(strips=strips).partition([robots] * len(at)))


def log_runlog(stream: "rr.RecordingStream", log: RunLog, profile: "Profile",
               events: Iterable["SafetyEvent"] = (), *, blueprint: bool = True,
               rows_per_write: int = 5000) -> int:
    """Replay a recorded RunLog into ``stream`` all at once, with the live entity paths.

    ``events`` are the run's safety events (RunOutcome.events or the session log's).
    Returns the number of ticks written. The caller owns the stream (sinks, flush).
    """
    layout = RunLayout.from_profile(profile)
    missing = [n for n in layout.names if n not in log.names]
    if missing:
        raise ValueError(f"run log has no robots {missing} of profile {profile.name!r}")
    if blueprint:
        stream.send_blueprint(make_blueprint(layout))
    writer = RerunWriter(stream, layout)
    writer.log_static()
    rows = rows_from_runlog(log, layout)
    evs = sorted((event_tuple(e) for e in events), key=lambda e: e[0])
    write_in_blocks(writer, rows, evs, rows_per_write)
    return len(rows)


def write_in_blocks(writer: "RerunWriter", rows: np.ndarray, events: Sequence[tuple], block_ticks: int,
                    after_block: Optional[Callable[[int], None]] = None) -> None:
    """Write ``rows`` in blocks of ``block_ticks`` ticks, each with the events up to its last tick
    (``events`` sorted by tick); ``after_block(rows_written)`` runs after each block (pacing)."""
    step = max(int(block_ticks), 1)
    j = 0
    for start in range(0, len(rows), step):
        block = rows[start : start + step]
        last_tick = block[-1, C_TICK]
        k = j
        while k < len(events) and events[k][0] <= last_tick:
            k += 1
        writer.write(block, events[j:k])
        j = k
        if after_block is not None:
            after_block(start + len(block))
    if j < len(events):
        writer.write(np.empty((0, writer.layout.width)), events[j:])

