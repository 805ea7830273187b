"""Live Rerun telemetry and replay of a recorded run into Rerun, with the same entity paths.

Shape::

    tick ─► TelemetryHub queue ─► RerunTelemetry.consume  (daemon process, asyncio loop)
                                     │ packs each sample into one row of floats and writes
                                     │ length-prefixed frames to a non-blocking socket
                                     ▼
                              writer process  (``python -c ... writer_process_main``)
                                     │ coalesces rows for ``flush_s``, then RerunWriter.write:
                                     │ a few record batches / send_columns per flush
                                     ▼
                              rerun.RecordingStream ─► viewer (spawn / connect / serve) and/or .rrd

Why a process: in rerun-sdk 0.41 one ``send_columns`` costs 100–250 µs of Python + Rust with
the GIL held, and ``connect_grpc`` / ``spawn`` block for 5–11 s when no viewer answers. Done in
the daemon's loop (or in a thread of it, which holds the same GIL), a flush of ~40 entities
delays ticks by milliseconds. The daemon process never imports rerun: ``consume`` costs one
``array('d')`` pack and one ``send`` per batch, and a writer that is slow, stuck connecting or
dead only makes frames pile up in a bounded buffer and then drop (counted), never blocks.

The writer outlives ``close()`` by a bounded time so a saved ``.rrd`` is completed even when
the daemon exits right after (and when the daemon is SIGKILLed, the writer sees EOF and still
finishes the file). :meth:`RerunTelemetry.wait_closed` waits for it.

Entity paths (``R`` a robot; the leader's series are χ, followers' are d, α)::

    arena/geofence, arena/reference              static: arena rectangle, leader's χ*(t) [m]
    arena/robots/R                               axle midpoint (x, y) [m; world frame]
    arena/front_points/R                         front point χ = (x + l cos θ, y + l sin θ) [m]
    arena/reference_point                        the leader's χ*(k·h) [m]
    arena/links/R                                arrow follower χ → leader χ [m]
    arena/trails/R                               recent χ as a line strip
    formation/R/{d, d_ref, alpha, alpha_ref}     follower: d, d* [m]; α, α* [rad]
    tracking/R/{chi_x, chi_x_ref, chi_y, chi_y_ref}   leader: χ, χ* [m]
    errors/R/{e_x, e_y} | errors/R/{e_d, e_alpha}     leader χ − χ* [m] | follower d − d* [m], α − α* [rad]
    commands/R/{v, omega}                        applied (v [m/s], ω [rad/s])
    estimates/R/{z_x, z_y} | estimates/R/{z_d, z_alpha}   disturbance estimates Φ̂ per channel
    timing/{lateness_ms, compute_ms, telemetry_drops}
    events                                       safety events (TextLog) at their tick
    formation_graph                              static: who follows whom (GraphNodes/GraphEdges)
    run                                          static: profile, controller, robots (TextDocument)

Time lines: ``tick`` (sequence k) and ``control_time`` (duration k·h [s]).
"""

from __future__ import annotations

import math
import os
import pickle
import select
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback
import uuid
from array import array
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Literal, Optional, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labctl.runlog import STATUS_CODES, RunLog
from labctl.telemetry import TelemetrySample

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

    from labctl.profile import Profile
    from labctl.runtime.safety import SafetyEvent

__all__ = [
    "RerunTarget",
    "RerunTelemetry",
    "RerunWriter",
    "RunLayout",
    "log_runlog",
    "make_blueprint",
    "rows_from_runlog",
    "writer_process_main",
]

DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"

# -- the row: one tick as a flat vector of floats --------------------------------------------
C_TICK, C_TIME, C_LATE, C_COMP, C_DROPS = range(5)
HEAD = 5
# per robot, in formation order, at HEAD + i * PER_ROBOT:
R_X, R_Y, R_TH, R_M0, R_M1, R_R0, R_R1, R_E0, R_E1, R_Z0, R_Z1, R_V, R_W, R_STATUS, R_SAT, R_LINK = range(16)
PER_ROBOT = 16

_NAN = float("nan")
_NAN2 = (_NAN, _NAN)
_NAN3 = (_NAN, _NAN, _NAN)
_NAN8 = (_NAN,) * 8
_NO_DATA = float(STATUS_CODES["no_data"])

_FRAME = struct.Struct("!I")
_MAX_FRAME = 64 * 1024 * 1024

PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
]
EVENT_LEVELS = {"estop": "ERROR", "stop": "WARN", "reject": "WARN", "resume": "INFO", "clear": "INFO"}


class RerunTarget(BaseModel):
    """Where the Rerun stream goes.

    mode: ``spawn`` a local viewer (listening on ``port``); ``connect`` to a running viewer at
    ``url``; ``serve`` gRPC on ``host:port`` for a remote viewer (``rerun rerun+http://HOST:PORT/proxy``);
    ``save`` only an ``.rrd`` at ``path``. With the other modes, ``path`` also saves the ``.rrd``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["spawn", "connect", "serve", "save"] = "save"
    url: str = DEFAULT_URL
    host: str = "0.0.0.0"
    port: int = Field(default=9876, ge=1, le=65535)
    path: Optional[Path] = None
    server_memory_limit: str = "1GiB"

    @model_validator(mode="after")
    def _check(self) -> "RerunTarget":
        if self.mode == "save" and self.path is None:
            raise ValueError("rerun target mode 'save' needs a path, e.g. path: run.rrd")
        if self.mode == "connect" and not self.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(
                f"rerun target url = {self.url!r}: expected rerun://, rerun+http:// or rerun+https://, "
                f"e.g. {DEFAULT_URL}"
            )
        return self

    def describe(self) -> str:
        where = {
            "spawn": f"spawned viewer on port {self.port}",
            "connect": f"viewer at {self.url}",
            "serve": f"gRPC server on {self.host}:{self.port}",
            "save": f"{self.path}",
        }[self.mode]
        if self.mode != "save" and self.path is not None:
            where += f" + {self.path}"
        return where


@dataclass(frozen=True)
class RunLayout:
    """What the writer needs to know about a run: robots, formation, arena, reference path."""

    names: tuple[str, ...]
    leader_of: dict[str, Optional[str]]
    root: str
    front_point_l: float
    tick_s: float
    geofence: Optional[tuple[tuple[float, float], tuple[float, float]]]
    reference_path: np.ndarray = field(repr=False)
    profile_name: str = ""
    controller: str = ""

    @classmethod
    def from_profile(cls, profile: "Profile", path_step_s: float = 0.02) -> "RunLayout":
        graph = profile.graph()
        trajectory = profile.trajectory()
        n = max(int(math.ceil(profile.duration_s / path_step_s)), 1)
        path = np.array([trajectory.point(i * profile.duration_s / n) for i in range(n + 1)], dtype=float)
        fence = profile.safety.geofence
        return cls(
            names=tuple(graph.order),
            leader_of=dict(graph.leader_of),
            root=graph.root,
            front_point_l=profile.geometry.front_point_l,
            tick_s=profile.tick_s,
            geofence=(tuple(fence.x), tuple(fence.y)) if fence is not None else None,
            reference_path=path,
            profile_name=profile.name,
            controller=profile.controller,
        )

    @property
    def width(self) -> int:
        return HEAD + PER_ROBOT * len(self.names)

    def base(self, name: str) -> int:
        return HEAD + PER_ROBOT * self.names.index(name)

    def color(self, name: str) -> tuple[int, int, int]:
        return PALETTE[self.names.index(name) % len(PALETTE)]


# -- packing: TelemetrySample / RunLog → rows -------------------------------------------------
def pack_sample(s: TelemetrySample, names: Sequence[str], drops: int, row: list[float]) -> None:
    """Append one sample's row to ``row`` (flat list of floats); layout of the C_/R_ constants."""
    out = s.out
    row.extend((s.tick, s.time_s, s.lateness_s, s.compute_s, drops))
    fresh, results, applied, link_up = out.fresh, out.results, out.applied, s.link_up
    for name in names:
        pose = fresh.get(name)
        row.extend(pose if pose is not None else _NAN3)
        res = results.get(name)
        if res is None:
            row.extend(_NAN8)
            status, sat = _NO_DATA, 0.0
        else:
            o = res.output
            row.extend(res.measurement)
            row.extend(o.reference)
            row.extend(o.e)
            row.extend(o.z_hat)
            status, sat = float(STATUS_CODES[o.status]), 1.0 if res.saturated else 0.0
        row.extend(applied.get(name, _NAN2))
        row.extend((status, sat, 1.0 if link_up.get(name) else 0.0))


def rows_from_runlog(log: RunLog, layout: RunLayout) -> np.ndarray:
    """The rows of a recorded run: tick, pose, measurement, reference, error, ẑ, command, status.

    Lateness, compute time, drops and link state are not in a RunLog (NaN).
    """
    n = len(log.t)
    rows = np.full((n, layout.width), np.nan)
    rows[:, C_TICK] = np.rint(log.t / log.tick_s)
    rows[:, C_TIME] = log.t
    for name in layout.names:
        i, b = log.index(name), layout.base(name)
        rows[:, b + R_X : b + R_TH + 1] = log.pose_measured[:, i, :]
        rows[:, b + R_M0 : b + R_M1 + 1] = log.measurement[:, i, :]
        rows[:, b + R_R0 : b + R_R1 + 1] = log.reference[:, i, :]
        rows[:, b + R_E0 : b + R_E1 + 1] = log.error[:, i, :]
        rows[:, b + R_Z0 : b + R_Z1 + 1] = log.z_hat[:, i, :]
        rows[:, b + R_V : b + R_W + 1] = log.command[:, i, :]
        rows[:, b + R_STATUS] = log.status[:, i]
        rows[:, b + R_SAT] = log.saturated[:, i]
    return rows


def event_tuple(e: "SafetyEvent") -> tuple[int, float, str, Optional[str], str]:
    return (e.tick, e.time_s, e.kind, e.robot, e.reason)


# -- the writer: rows → Rerun (used by the live writer process and by replay) ---------------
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
        self._last_pose: dict[str, Optional[np.ndarray]] = {n: None for n in layout.names}
        self._trails: dict[str, deque] = {n: deque(maxlen=trail_points) for n in layout.names}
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
        edges = [(n, lay.leader_of[n]) for n in lay.names if lay.leader_of[n] is not None]
        s.log("formation_graph", rr.GraphNodes(node_ids=list(lay.names), labels=list(lay.names),
                                               colors=[lay.color(n) for n in lay.names]), static=True)
        s.log("formation_graph", rr.GraphEdges(edges=edges, graph_type="directed"), static=True)
        followers = ", ".join(f"{n} → {lay.leader_of[n]}" for n in lay.names if lay.leader_of[n])
        s.log("run", rr.TextDocument(
            f"# {lay.profile_name}\n\ncontroller: **{lay.controller}**, tick {lay.tick_s * 1e3:g} ms, "
            f"front point l = {lay.front_point_l:g} m\n\nleader: {lay.root}; follows: {followers or '—'}\n",
            media_type="text/markdown"), static=True)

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
    def write(self, rows: np.ndarray, events: Iterable[tuple] = ()) -> None:
        """Log a block of rows (n × layout.width, ticks ascending) and the events among them."""
        import rerun as rr

        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2 or rows.shape[1] != self.layout.width:
            raise ValueError(f"rows must be n x {self.layout.width}, got {rows.shape}")
        events = list(events)
        if len(rows):
            ticks = rows[:, C_TICK].astype(np.int64)
            times_ns = np.rint(rows[:, C_TIME] * 1e9).astype(np.int64)
            self._send_scalars(ticks, times_ns, self._scalar_columns(rows))
            self._send_arena(rows, ticks, times_ns)
            self.rows_written += len(rows)
        if events:
            ev_ticks = np.array([e[0] for e in events], dtype=np.int64)
            ev_times = np.array([e[1] for e in events], dtype=float)
            texts = [f"{e[2]} {e[3] or 'all'}: {e[4]}" for e in events]
            levels = [EVENT_LEVELS.get(e[2], "INFO") for e in events]
            self.stream.send_columns("events", self._index(rr, ev_ticks, ev_times),
                                     rr.TextLog.columns(text=texts, level=levels))

    @staticmethod
    def _index(rr: Any, ticks: np.ndarray, times_s: np.ndarray) -> list:
        return [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("control_time", duration=times_s)]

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

    def _send_scalars(self, ticks: np.ndarray, times_ns: np.ndarray, cols: list[tuple[str, np.ndarray]]) -> None:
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
            tk, tn = (ticks, times_ns) if mask is None else (ticks[mask], times_ns[mask])
            arrays = [pa.array(tk), pa.array(tn.view("timedelta64[ns]"))]
            arrays += [pa.array(v if mask is None else v[mask]) for _, v in items]
            schema = pa.schema(self._index_fields + [self._field(p) for p, _ in items])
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

    def _send_arena(self, rows: np.ndarray, ticks: np.ndarray, times_ns: np.ndarray) -> None:
        import rerun as rr

        lay, s = self.layout, self.stream
        times_s = times_ns / 1e9
        chi: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for name in lay.names:
            pose, valid = self._filled_poses(rows, name)
            front = pose[:, :2] + lay.front_point_l * np.column_stack((np.cos(pose[:, 2]), np.sin(pose[:, 2])))
            chi[name] = (front, valid)
            if not valid.any():
                continue
            idx = self._index(rr, ticks[valid], times_s[valid])
            s.send_columns(f"arena/robots/{name}", idx, rr.Points2D.columns(positions=pose[valid, :2]))
            s.send_columns(f"arena/front_points/{name}", idx, rr.Points2D.columns(positions=front[valid]))
        # leader's reference point χ*(k·h)
        b = lay.base(lay.root)
        ref = rows[:, b + R_R0 : b + R_R1 + 1]
        ok = ~np.isnan(ref).any(axis=1)
        if ok.any():
            s.send_columns("arena/reference_point", self._index(rr, ticks[ok], times_s[ok]),
                           rr.Points2D.columns(positions=ref[ok]))
        for name in lay.names:
            leader = lay.leader_of[name]
            if leader is None:
                continue
            (f, fv), (l, lv) = chi[name], chi[leader]
            ok = fv & lv
            if ok.any():
                s.send_columns(f"arena/links/{name}", self._index(rr, ticks[ok], times_s[ok]),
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
                s.send_columns(f"arena/trails/{name}", self._index(rr, ticks[at_a], times_s[at_a]),
                               rr.LineStrips2D.columns(strips=strips))


def make_blueprint(layout: RunLayout) -> "rrb.Blueprint":
    """Arena from above on the left (big), time series on the right, events and graph below."""
    import rerun.blueprint as rrb

    names = layout.names
    followers = [n for n in names if layout.leader_of[n] is not None]
    root = layout.root

    def ts(title: str, paths: list[str]) -> "rrb.TimeSeriesView":
        return rrb.TimeSeriesView(name=title, origin="/", contents=[f"+ /{p}" for p in paths] or ["- /**"],
                                  plot_legend=rrb.PlotLegend(corner="RightBottom"))

    arena_kwargs: dict[str, Any] = {}
    if layout.geofence is not None:
        (x0, x1), (y0, y1) = layout.geofence
        arena_kwargs["visual_bounds"] = rrb.VisualBounds2D(x_range=[x0, x1], y_range=[y0, y1])
    arena = rrb.Spatial2DView(name="Arena (top view) [m]", origin="/arena", **arena_kwargs)
    series = rrb.Grid(
        ts("d vs d* [m]", [f"formation/{n}/{c}" for n in followers for c in ("d", "d_ref")]),
        ts("α vs α* [rad]", [f"formation/{n}/{c}" for n in followers for c in ("alpha", "alpha_ref")]),
        ts(f"{root}: χ vs χ* [m]", [f"tracking/{root}/**"]),
        ts("errors [m]", [f"errors/{root}/e_x", f"errors/{root}/e_y"] + [f"errors/{n}/e_d" for n in followers]),
        ts("angle errors α − α* [rad]", [f"errors/{n}/e_alpha" for n in followers]),
        ts("disturbance estimates ẑ", ["estimates/**"]),
        ts("v [m/s]", [f"commands/{n}/v" for n in names]),
        ts("ω [rad/s]", [f"commands/{n}/omega" for n in names]),
        ts("tick timing [ms] / drops", ["timing/**"]),
        grid_columns=3,
        name="Time series",
    )
    lower = rrb.Tabs(
        rrb.TextLogView(name="Safety events", origin="/events"),
        rrb.GraphView(name="Formation", origin="/formation_graph"),
        rrb.TextDocumentView(name="Run", origin="/run"),
    )
    left = rrb.Vertical(arena, lower, row_shares=[3, 1])
    return rrb.Blueprint(
        rrb.Horizontal(left, series, column_shares=[2, 3]),
        rrb.TimePanel(timeline="control_time"),
        collapse_panels=True,
    )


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


# -- framing over a stream socket -----------------------------------------------------------
def _frame(obj: Any) -> bytes:
    payload = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return _FRAME.pack(len(payload)) + payload


class _FrameBuffer:
    """Incoming bytes → complete frames."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[Any]:
        self.buf += data
        out = []
        while len(self.buf) >= _FRAME.size:
            (n,) = _FRAME.unpack_from(self.buf)
            if n > _MAX_FRAME:
                raise ValueError(f"telemetry frame of {n} bytes is larger than {_MAX_FRAME}")
            if len(self.buf) < _FRAME.size + n:
                break
            out.append(pickle.loads(bytes(self.buf[_FRAME.size : _FRAME.size + n])))
            del self.buf[: _FRAME.size + n]
        return out


@dataclass(frozen=True)
class _WriterConfig:
    layout: RunLayout
    target: RerunTarget
    application_id: str
    recording_id: str
    recording_name: Optional[str]
    flush_s: float
    flush_timeout_s: float
    disconnect_timeout_s: float
    watchdog_s: float


# -- the daemon side --------------------------------------------------------------------------
class RerunTelemetry:
    """TelemetryConsumer that streams a run to Rerun through a writer process.

    ``start()`` launches the writer (``subprocess.Popen``, ~1 ms) and returns; the writer
    attaches its sinks (spawn/connect can take seconds) while already accepting rows, which
    the SDK buffers until a sink is attached. ``consume`` packs the batch and sends it without
    blocking; when the writer cannot keep up, frames wait in a bounded buffer
    (``max_pending_bytes``) and beyond it are dropped and counted (``send_drops``). ``close()``
    hands over what is left within ``close_wait_s`` and returns; the writer then finishes on
    its own within ``flush_timeout_s + disconnect_timeout_s`` (hard cap ``watchdog_s``).
    """

    name = "rerun"

    def __init__(
        self,
        profile: "Profile",
        target: RerunTarget,
        application_id: str = "labctl",
        recording_name: Optional[str] = None,
        *,
        recording_id: Optional[str] = None,
        queue_length: Optional[int] = None,
        flush_s: float = 0.2,
        max_pending_bytes: int = 8 * 1024 * 1024,
        close_wait_s: float = 0.25,
        flush_timeout_s: float = 2.0,
        disconnect_timeout_s: float = 6.0,
        watchdog_s: float = 20.0,
        python: str = sys.executable,
    ) -> None:
        self.profile = profile
        self.target = target
        self.layout = RunLayout.from_profile(profile)
        self.queue_length = int(queue_length) if queue_length is not None else max(int(round(2.0 / profile.tick_s)), 1)
        self.config = _WriterConfig(
            layout=self.layout,
            target=target,
            application_id=application_id,
            recording_id=recording_id or str(uuid.uuid4()),
            recording_name=recording_name or profile.name,
            flush_s=flush_s,
            flush_timeout_s=flush_timeout_s,
            disconnect_timeout_s=disconnect_timeout_s,
            watchdog_s=watchdog_s,
        )
        self.max_pending_bytes = max_pending_bytes
        self.close_wait_s = close_wait_s
        self.python = python
        self._names = self.layout.names
        self._proc: Optional[subprocess.Popen] = None
        self._sock: Optional[socket.socket] = None
        self._out = bytearray()
        self._pending: deque[list[int]] = deque()  # [bytes of a frame not yet sent, its samples]
        self._in = _FrameBuffer()
        self._closed = False
        self.writer_dead = False
        self.hub_drops = 0
        self.send_drops = 0
        self.samples_sent = 0
        self.status = "not started"
        self.server_uri: Optional[str] = None

    @property
    def drops(self) -> int:
        """Samples that never reached the writer: dropped by the hub queue or the send buffer."""
        return self.hub_drops + self.send_drops

    def start(self) -> None:
        """Launch the writer process; returns at once (idempotent)."""
        if self._proc is not None or self._closed:
            return
        parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            for sock in (parent, child):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        except OSError:
            pass
        code = "import sys; from labctl.telemetry.rerun_sink import writer_process_main; writer_process_main(sys.argv[1:])"
        try:
            self._proc = subprocess.Popen(
                [self.python, "-c", code, str(child.fileno())],
                pass_fds=[child.fileno()],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                start_new_session=True,  # a Ctrl-C at the terminal must not cut the final flush
            )
        except OSError as exc:
            parent.close()
            self.writer_dead = True
            self.status = f"failed: cannot start the Rerun writer: {exc}"
            return
        finally:
            child.close()
        parent.setblocking(False)
        self._sock = parent
        self.status = "starting"
        self._queue(_frame(("config", self.config)), 0)
        self._pump()

    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        """Pack a batch and hand it to the writer; never blocks."""
        if self._proc is None and not self._closed:
            self.start()
        self.hub_drops += dropped
        if not samples:
            return
        if self.writer_dead or self._sock is None:
            self.send_drops += len(samples)
            return
        row: list[float] = []
        events = []
        drops = self.drops
        names = self._names
        for s in samples:
            pack_sample(s, names, drops, row)
            if s.out.events:
                events.extend(event_tuple(e) for e in s.out.events)
        frame = _frame(("rows", len(samples), array("d", row).tobytes(), events))
        if len(self._out) + len(frame) > self.max_pending_bytes:
            self.send_drops += len(samples)
        else:
            self._queue(frame, len(samples))
        self._pump()
        self._poll()

    def _queue(self, frame: bytes, samples: int) -> None:
        self._out += frame
        self._pending.append([len(frame), samples])

    def _pump(self) -> bool:
        """Send as much of the pending bytes as the socket takes now; False if the writer is gone."""
        sock = self._sock
        if sock is None or self.writer_dead:
            return False
        while self._out:
            try:
                sent = sock.send(self._out, socket.MSG_NOSIGNAL)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                self._writer_gone(f"writer gone: {exc.strerror or exc}")
                return False
            del self._out[:sent]
            self._account(sent)
        return True

    def _account(self, sent: int) -> None:
        pending = self._pending
        while sent and pending:
            head = pending[0]
            take = min(sent, head[0])
            head[0] -= take
            sent -= take
            if head[0] == 0:
                self.samples_sent += head[1]
                pending.popleft()

    def _drop_pending(self) -> None:
        self.send_drops += sum(n for _, n in self._pending)
        self._pending.clear()
        self._out.clear()

    def _writer_gone(self, why: str) -> None:
        self.writer_dead = True
        self._drop_pending()
        code = self._proc.poll() if self._proc is not None else None
        self.status = f"{why}" + (f" (exit code {code})" if code is not None else "")

    def _poll(self) -> None:
        """Read status messages from the writer without blocking."""
        sock = self._sock
        if sock is None:
            return
        while True:
            try:
                data = sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if not data:
                return
            for msg in self._in.feed(data):
                if msg[0] == "status":
                    self.status = msg[1]
                    if len(msg) > 2 and msg[2]:
                        self.server_uri = msg[2]

    def close(self) -> None:
        """Hand the rest to the writer within ``close_wait_s`` and return (the writer finishes)."""
        if self._closed:
            return
        self._closed = True
        sock = self._sock
        if sock is None:
            return
        deadline = time.monotonic() + self.close_wait_s
        if not self.writer_dead:
            self._queue(_frame(("close",)), 0)
            while self._pump() and self._out:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                select.select([], [sock], [], left)
        self._poll()
        if self._out:
            self.status = f"closed with {sum(n for _, n in self._pending)} samples not handed to the writer"
            self._drop_pending()
        try:
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        if self._proc is not None:
            left = deadline - time.monotonic()
            if left > 0:
                try:
                    self._proc.wait(left)
                except subprocess.TimeoutExpired:
                    pass
        sock.close()
        self._sock = None

    def wait_closed(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the writer to finish (e.g. before reading the .rrd)."""
        if self._proc is None:
            return True
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return False
        return True

    @property
    def writer_exit_code(self) -> Optional[int]:
        return None if self._proc is None else self._proc.poll()


# -- the writer process -----------------------------------------------------------------------
def _sinks(target: RerunTarget) -> tuple[list, Optional[str]]:
    import rerun as rr

    sinks: list = []
    uri = None
    if target.mode == "spawn":
        rr.spawn(port=target.port, connect=False)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{target.port}/proxy"))
    elif target.mode == "connect":
        sinks.append(rr.GrpcSink(target.url))
    elif target.mode == "serve":
        server = rr.GrpcServerSink(target.host, target.port, server_memory_limit=target.server_memory_limit)
        uri = server.uri
        sinks.append(server)
    if target.path is not None:
        Path(target.path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(target.path)))
    return sinks, uri


ATTACH_WAIT_S = 1.0
"""At shutdown the writer waits this long [s] for its sinks to attach (a file sink takes
milliseconds; a viewer that does not answer is given up on)."""


class _Writer:
    def __init__(self, sock: socket.socket, config: _WriterConfig) -> None:
        import rerun as rr

        self.sock = sock
        self.config = config
        self.send_lock = threading.Lock()
        self.stream = rr.RecordingStream(config.application_id, recording_id=config.recording_id)
        if config.recording_name:
            self.stream.send_recording_name(config.recording_name)
        self.writer = RerunWriter(self.stream, config.layout)
        self.blueprint = make_blueprint(config.layout)

    def report(self, text: str, uri: Optional[str] = None) -> None:
        try:
            with self.send_lock:
                self.sock.sendall(_frame(("status", text, uri)), socket.MSG_NOSIGNAL)
        except OSError:
            pass

    def attach(self) -> None:
        """Attach the sinks (may block for seconds: spawn, connect); the stream buffers meanwhile."""
        target = self.config.target
        try:
            sinks, uri = _sinks(target)
            self.stream.set_sinks(*sinks, default_blueprint=self.blueprint)
        except Exception as exc:  # any SDK failure: report it, keep draining the socket
            self.report(f"failed: {target.describe()}: {type(exc).__name__}: {exc}")
            return
        self.report(f"streaming to {target.describe()}", uri)

    def run(self, frames: _FrameBuffer, early: Sequence[Any] = ()) -> None:
        """Every ``flush_s``: take whatever the socket holds and write it; on close/EOF, finish.

        The writer polls instead of waiting on the socket, so the daemon's ``send`` never wakes
        a process (a wake-up can preempt the sender on a busy CPU) and each flush is one block.
        """
        try:
            os.nice(10)  # best effort: telemetry yields the CPU to the control loop
        except OSError:
            pass
        self.attacher = threading.Thread(target=self.attach, name="rerun-attach", daemon=True)
        self.attacher.start()
        self.writer.log_static()
        width = self.config.layout.width
        flush_s = self.config.flush_s
        next_flush = time.monotonic() + flush_s
        messages, done = list(early), False  # frames that came in the same read as the config
        while True:
            rows: list[np.ndarray] = []
            events: list[tuple] = []
            for msg in messages:
                if msg[0] == "rows":
                    _, n, raw, evs = msg
                    rows.append(np.frombuffer(raw, dtype=np.float64).reshape(n, width))
                    events.extend(evs)
                elif msg[0] == "close":
                    done = True
            if rows or events:
                self.writer.write(np.concatenate(rows) if rows else np.empty((0, width)), events)
            if done:
                break
            time.sleep(max(0.0, next_flush - time.monotonic()))
            next_flush = max(next_flush + flush_s, time.monotonic())
            messages, done = self._receive(frames)
        self.shutdown()

    def _receive(self, frames: _FrameBuffer) -> tuple[list[Any], bool]:
        """Everything the socket holds now, without waiting; (frames, EOF seen)."""
        messages: list[Any] = []
        while True:
            try:
                data = self.sock.recv(1 << 20, socket.MSG_DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return messages, False
            except OSError:
                return messages, True
            if not data:
                return messages, True
            messages.extend(frames.feed(data))

    def shutdown(self) -> None:
        """Flush and disconnect, each bounded; a watchdog ends the process if the SDK hangs."""
        watchdog = threading.Timer(self.config.watchdog_s, os._exit, (3,))
        watchdog.daemon = True
        watchdog.start()
        # the sinks must be attached before flushing, or a short run's data never reaches the .rrd
        attacher = getattr(self, "attacher", None)
        if attacher is not None:
            attacher.join(min(ATTACH_WAIT_S, self.config.watchdog_s / 2))
        try:
            self.stream.flush(timeout_sec=self.config.flush_timeout_s)
        except Exception:  # a viewer that never answered: what it did not get is dropped
            pass
        t = threading.Thread(target=self.stream.disconnect, name="rerun-disconnect", daemon=True)
        t.start()
        t.join(self.config.disconnect_timeout_s)


def writer_process_main(argv: Optional[Sequence[str]] = None) -> None:
    """Entry of the writer process: ``argv[0]`` is the fd of its end of the socket pair."""
    args = list(sys.argv[1:] if argv is None else argv)
    sock = socket.socket(fileno=int(args[0]))
    sock.setblocking(True)
    frames = _FrameBuffer()
    config: Optional[_WriterConfig] = None
    early: list[Any] = []
    while config is None:
        data = sock.recv(1 << 20)
        if not data:
            os._exit(0)
        for msg in frames.feed(data):
            if config is None and msg[0] == "config":
                config = msg[1]
            elif config is not None:
                early.append(msg)
    code = 0
    try:
        _Writer(sock, config).run(frames, early)
    except BaseException:  # report whatever stopped the writer, then leave without teardown
        traceback.print_exc()
        code = 2
    finally:
        sys.stderr.flush()
        os._exit(code)  # skip interpreter teardown: the stream is flushed and disconnected (bounded)
