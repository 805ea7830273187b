"""Rows, events and fault totals → an explicit ``rr.RecordingStream`` (used by the live writer
process and by replay), and the replay of a recorded RunLog with the live entity paths."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any, Callable, Iterable, Optional, Sequence

import numpy as np

from labctl.runlog import RunLog
from labctl.telemetry.rerun.blueprint import make_blueprint
from labctl.telemetry.rerun.layout import (
    C_COMP,
    C_DROPS,
    C_LATE,
    C_TICK,
    C_TIME,
    C_WALL,
    R_E0,
    R_E1,
    R_M0,
    R_M1,
    R_R0,
    R_R1,
    R_TH,
    R_V,
    R_W,
    R_X,
    R_Z0,
    R_Z1,
    FaultSample,
    RunLayout,
    event_tuple,
    fault_entity,
    rows_from_runlog,
)

if TYPE_CHECKING:
    import rerun as rr

    from labctl.profile import Profile
    from labctl.runtime.safety import SafetyEvent

BANDS = (("bands/position", 0, "position band"), ("bands/distance", 1, "distance band"),
         ("bands/angle", 2, "angle band"))
"""(entity path, index into RunLayout.bands, legend) of the settling bands drawn with the errors."""

EVENT_LEVELS = {"estop": "ERROR", "stop": "WARN", "reject": "WARN", "resume": "INFO", "clear": "INFO"}


class RerunWriter:
    """Writes rows and events to an explicit ``rr.RecordingStream`` with a handful of calls.

    Scalar series go out as one Arrow record batch per flush (one chunk per entity, built in
    Rust); NaN samples are left out of their series. Arena entities use ``send_columns``.
    Trails are logged every ``trail_every`` ticks (by tick index, so live and replay agree)
    with the last ``trail_points`` sampled front points.
    """

    def __init__(self, stream: "rr.RecordingStream", layout: RunLayout, trail_every: int = 10,
                 trail_points: int = 100) -> None:
        import pyarrow as pa

        self.stream = stream
        self.layout = layout
        self.trail_every = max(int(trail_every), 1)
        self._pa = pa
        self._fields: dict[str, Any] = {}
        self._index_fields = [
            pa.field("tick", pa.int64(), metadata={b"rerun:kind": b"index", b"rerun:index_name": b"tick"}),
            pa.field("control_time", pa.duration("ns"),
                     metadata={b"rerun:kind": b"index", b"rerun:index_name": b"control_time"}),
        ]
        self._wall_field = pa.field("wall_time", pa.timestamp("ns"),
                                    metadata={b"rerun:kind": b"index", b"rerun:index_name": b"wall_time"})
        self._last_pose: dict[str, Optional[np.ndarray]] = {n: None for n in layout.names}
        self._trails: dict[str, deque] = {n: deque(maxlen=trail_points) for n in layout.names}
        self._fault_paths: dict[str, str] = {}  # fault key → entity path, in order of appearance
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
        s.log("arena/reference_point", rr.Points2D.from_fields(colors=[(120, 120, 120)], radii=[0.012],
                                                               labels=["χ*"]), static=True)
        half_base = 0.06
        for name in lay.names:
            c = lay.color(name)
            s.log(f"arena/robots/{name}", rr.Points2D.from_fields(colors=[c], radii=[half_base], labels=[name],
                                                                  show_labels=True), static=True)
            s.log(f"arena/front_points/{name}", rr.Points2D.from_fields(colors=[c], radii=[0.012]), static=True)
            s.log(f"arena/trails/{name}", rr.LineStrips2D.from_fields(colors=[c], radii=[0.003]), static=True)
            if lay.leader_of[name] is not None:
                s.log(f"arena/links/{name}", rr.Arrows2D.from_fields(colors=[(90, 90, 90)], radii=[0.003]),
                      static=True)
            for path, label, width in self._series(name):
                shade = c if not path.endswith("_ref") else tuple(int(0.55 * v + 0.45 * 255) for v in c)
                s.log(path, rr.SeriesLines(colors=[shade], names=[label], widths=[width]), static=True)
        for path, label in (("timing/lateness_ms", "tick lateness [ms]"), ("timing/compute_ms", "tick compute [ms]"),
                            ("timing/telemetry_drops", "telemetry drops")):
            s.log(path, rr.SeriesLines(names=[label]), static=True)
        self._log_bands(rr)
        edges = [(n, lay.leader_of[n]) for n in lay.names if lay.leader_of[n] is not None]
        s.log("formation_graph", rr.GraphNodes(node_ids=list(lay.names), labels=list(lay.names),
                                               colors=[lay.color(n) for n in lay.names]), static=True)
        s.log("formation_graph", rr.GraphEdges(edges=edges, graph_type="directed"), static=True)
        followers = ", ".join(f"{n} → {lay.leader_of[n]}" for n in lay.names if lay.leader_of[n])
        s.log("run", rr.TextDocument(
            f"# {lay.profile_name}\n\ncontroller: **{lay.controller}**, tick {lay.tick_s * 1e3:g} ms, "
            f"front point l = {lay.front_point_l:g} m\n\nleader: {lay.root}; follows: {followers or '—'}\n",
            media_type="text/markdown"), static=True)

    def _log_bands(self, rr: Any) -> None:
        """Styles of the ±settling bands (one entity per band, instances +b and −b)."""
        for path, _, label in BANDS:
            self.stream.log(path, rr.SeriesLines(colors=[(150, 150, 150)] * 2, names=[f"+{label}", f"−{label}"],
                                                 widths=[0.75, 0.75]), static=True)

    def _send_bands(self, rr: Any, ticks: np.ndarray, times_ns: np.ndarray, wall_ns: Optional[np.ndarray]) -> None:
        """The bands at a block's first and last tick: flat lines that grow with the data (never
        ahead of it, so a viewer following the run stays at the run's latest tick)."""
        pick = np.array([0, len(ticks) - 1]) if len(ticks) > 1 else np.array([0])
        index = [rr.TimeColumn("tick", sequence=ticks[pick]),
                 rr.TimeColumn("control_time", duration=times_ns[pick].view("timedelta64[ns]"))]
        if wall_ns is not None:
            index.append(rr.TimeColumn("wall_time", timestamp=wall_ns[pick].view("datetime64[ns]")))
        for path, band, _ in BANDS:
            b = self.layout.bands[band]
            self.stream.send_columns(path, index, rr.Scalars.columns(scalars=np.tile([b, -b], (len(pick), 1))))

    def _series(self, name: str) -> list[tuple[str, str, float]]:
        """(entity path, legend label, line width) of every scalar series of a robot."""
        if name == self.layout.root:
            m = [(f"tracking/{name}/chi_x", f"{name} χx", 1.5), (f"tracking/{name}/chi_x_ref", f"{name} χx*", 1.0),
                 (f"tracking/{name}/chi_y", f"{name} χy", 1.5), (f"tracking/{name}/chi_y_ref", f"{name} χy*", 1.0)]
            e = [(f"errors/{name}/e_x", f"{name} ex", 1.5), (f"errors/{name}/e_y", f"{name} ey", 1.5)]
            z = [(f"estimates/{name}/z_x", f"{name} ẑx", 1.5), (f"estimates/{name}/z_y", f"{name} ẑy", 1.5)]
        else:
            m = [(f"formation/{name}/d", f"{name} d", 1.5), (f"formation/{name}/d_ref", f"{name} d*", 1.0),
                 (f"formation/{name}/alpha", f"{name} α", 1.5), (f"formation/{name}/alpha_ref", f"{name} α*", 1.0)]
            e = [(f"errors/{name}/e_d", f"{name} ed", 1.5), (f"errors/{name}/e_alpha", f"{name} eα", 1.5)]
            z = [(f"estimates/{name}/z_d", f"{name} ẑd", 1.5), (f"estimates/{name}/z_alpha", f"{name} ẑα", 1.5)]
        c = [(f"commands/{name}/v", f"{name} v", 1.5), (f"commands/{name}/omega", f"{name} ω", 1.5)]
        return m + e + z + c

    # per batch ---------------------------------------------------------------------------
    def write(self, rows: np.ndarray, events: Iterable[tuple] = (), faults: Sequence[FaultSample] = ()) -> None:
        """Log a block of rows (n × layout.width, ticks ascending), the events among them and the
        fault totals of the ticks that carried them (``faults/<key>``, one scalar series per key)."""
        import rerun as rr

        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != self.layout.width:
            raise ValueError(f"rows must be n x {self.layout.width}, got {rows.shape}")
        events = list(events)
        wall_of: dict[int, float] = {}
        if len(rows):
            ticks = rows[:, C_TICK].astype(np.int64)
            times_ns = np.rint(rows[:, C_TIME] * 1e9).astype(np.int64)
            wall = rows[:, C_WALL]
            wall_ns = np.rint(wall * 1e9).astype(np.int64) if np.isfinite(wall).all() else None
            if wall_ns is not None:
                wall_of = dict(zip(ticks.tolist(), wall.tolist()))
            self._send_scalars(ticks, times_ns, self._scalar_columns(rows), wall_ns)
            self._send_arena(rows, ticks, times_ns, wall_ns)
            self._send_bands(rr, ticks, times_ns, wall_ns)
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
        """One record batch for all keys (a key absent from a sample is left out of its series)."""
        paths = self._fault_paths
        for _, _, totals in faults:
            for key in totals:
                if key not in paths:
                    path = fault_entity(key)
                    if path in paths.values():  # two keys that differ only in unsafe characters
                        path += f"_{len(paths)}"
                    paths[key] = path
                    self.stream.log(path, rr.SeriesLines(names=[key]), static=True)
        keys = sorted({k for _, _, totals in faults for k in totals})
        ticks = np.array([f[0] for f in faults], dtype=np.int64)
        times_ns = np.rint(self._control_s(ticks) * 1e9).astype(np.int64)
        walls = self._walls(ticks, wall_of)
        cols = [(paths[k], np.array([f[2].get(k, np.nan) for f in faults], dtype=float)) for k in keys]
        self._send_scalars(ticks, times_ns, cols, None if walls is None else np.rint(walls * 1e9).astype(np.int64))

    @staticmethod
    def _index(rr: Any, ticks: np.ndarray, times_s: np.ndarray, wall_s: Optional[np.ndarray] = None) -> list:
        """Time columns: ``tick`` (k), ``control_time`` (k·h [s]) and, when known, ``wall_time``."""
        ns = np.rint(np.asarray(times_s, dtype=float) * 1e9).astype(np.int64)  # rounded, not truncated
        cols = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("control_time", duration=ns.view("timedelta64[ns]"))]
        if wall_s is not None:
            ns = np.rint(np.asarray(wall_s, dtype=float) * 1e9).astype(np.int64)
            cols.append(rr.TimeColumn("wall_time", timestamp=ns.view("datetime64[ns]")))
        return cols

    def _scalar_columns(self, rows: np.ndarray) -> list[tuple[str, np.ndarray]]:
        cols: list[tuple[str, np.ndarray]] = []
        for name in self.layout.names:
            b = self.layout.base(name)
            paths = [p for p, _, _ in self._series(name)]
            # order of _series: m0, r0, m1, r1, e0, e1, z0, z1, v, w
            offsets = [R_M0, R_R0, R_M1, R_R1, R_E0, R_E1, R_Z0, R_Z1, R_V, R_W]
            cols.extend((p, rows[:, b + o]) for p, o in zip(paths, offsets))
        cols.append(("timing/lateness_ms", rows[:, C_LATE] * 1e3))
        cols.append(("timing/compute_ms", rows[:, C_COMP] * 1e3))
        cols.append(("timing/telemetry_drops", rows[:, C_DROPS]))
        return cols

    def _field(self, path: str) -> Any:
        f = self._fields.get(path)
        if f is None:
            pa = self._pa
            f = pa.field(f"/{path}:Scalars:scalars", pa.float64(), metadata={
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
        """One record batch per distinct validity mask (usually one): Rust splits it per entity."""
        pa = self._pa
        groups: dict[bytes, tuple[Optional[np.ndarray], list[tuple[str, np.ndarray]]]] = {}
        for path, values in cols:
            ok = ~np.isnan(values)
            if ok.all():
                groups.setdefault(b"", (None, []))[1].append((path, values))
            elif ok.any():
                groups.setdefault(ok.tobytes(), (ok, []))[1].append((path, values))
        for mask, items in groups.values():
            pick = slice(None) if mask is None else mask
            arrays = [pa.array(ticks[pick]), pa.array(times_ns[pick].view("timedelta64[ns]"))]
            index = list(self._index_fields)
            if wall_ns is not None:
                arrays.append(pa.array(wall_ns[pick].view("datetime64[ns]")))
                index.append(self._wall_field)
            arrays += [pa.array(v[pick]) for _, v in items]
            schema = pa.schema(index + [self._field(p) for p, _ in items])
            self.stream.send_record_batch(pa.RecordBatch.from_arrays(arrays, schema=schema))

    def _filled_poses(self, rows: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Pose rows forward-filled over ticks without a fresh pose; (poses n×3, valid mask)."""
        b = self.layout.base(name)
        pose = rows[:, b + R_X : b + R_TH + 1]
        ok = ~np.isnan(pose).any(axis=1)
        n = len(rows)
        idx = np.where(ok, np.arange(n), -1)
        np.maximum.accumulate(idx, out=idx)
        filled = np.empty_like(pose)
        have = idx >= 0
        filled[have] = pose[idx[have]]
        last = self._last_pose[name]
        if last is not None:
            filled[~have] = last
            valid = np.ones(n, dtype=bool)
        else:
            filled[~have] = np.nan
            valid = have
        if valid.any():
            self._last_pose[name] = filled[np.flatnonzero(valid)[-1]].copy()
        return filled, valid

    def _send_arena(self, rows: np.ndarray, ticks: np.ndarray, times_ns: np.ndarray,
                    wall_ns: Optional[np.ndarray] = None) -> None:
        import rerun as rr

        lay, s = self.layout, self.stream

        def index(pick: Any) -> list:
            cols = [rr.TimeColumn("tick", sequence=ticks[pick]),
                    rr.TimeColumn("control_time", duration=times_ns[pick].view("timedelta64[ns]"))]
            if wall_ns is not None:
                cols.append(rr.TimeColumn("wall_time", timestamp=wall_ns[pick].view("datetime64[ns]")))
            return cols

        chi: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name in lay.names:
            pose, valid = self._filled_poses(rows, name)
            front = pose[:, :2] + lay.front_point_l * np.column_stack((np.cos(pose[:, 2]), np.sin(pose[:, 2])))
            chi[name] = (front, valid)
            if not valid.any():
                continue
            idx = index(valid)
            s.send_columns(f"arena/robots/{name}", idx, rr.Points2D.columns(positions=pose[valid, :2]))
            s.send_columns(f"arena/front_points/{name}", idx, rr.Points2D.columns(positions=front[valid]))
        # leader's reference point χ*(k·h)
        b = lay.base(lay.root)
        ref = rows[:, b + R_R0 : b + R_R1 + 1]
        ok = ~np.isnan(ref).any(axis=1)
        if ok.any():
            s.send_columns("arena/reference_point", index(ok),
                           rr.Points2D.columns(positions=ref[ok]))
        for name in lay.names:
            leader = lay.leader_of[name]
            if leader is None:
                continue
            (f, fv), (l, lv) = chi[name], chi[leader]
            ok = fv & lv
            if ok.any():
                s.send_columns(f"arena/links/{name}", index(ok),
                               rr.Arrows2D.columns(origins=f[ok], vectors=(l - f)[ok]))
        # trails: every trail_every ticks, the last trail_points sampled front points
        sampled = np.flatnonzero(ticks % self.trail_every == 0)
        for name in lay.names:
            front, valid = chi[name]
            trail = self._trails[name]
            strips, at = [], []
            for j in sampled:
                if valid[j]:
                    trail.append((float(front[j, 0]), float(front[j, 1])))
                    if len(trail) >= 2:
                        strips.append(np.array(trail))
                        at.append(j)
            if strips:
                at_a = np.array(at)
                s.send_columns(f"arena/trails/{name}", index(at_a),
                               rr.LineStrips2D.columns(strips=strips))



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

