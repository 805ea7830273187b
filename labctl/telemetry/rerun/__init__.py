"""Live Rerun telemetry and replay of a recorded run into Rerun, with the same entity paths.

Shape::

    tick ─► TelemetryHub queue ─► RerunTelemetry.consume  (process.py; daemon process, asyncio loop)
                                     │ packs each sample into one row of floats and writes
                                     │ length-prefixed frames to a non-blocking socket
                                     ▼
                              writer process  (child.py: ``python -c ... writer_process_main``)
                                     │ coalesces rows for ``flush_s`` (live) / ``file_block_s`` (.rrd), then
                                     │ RerunWriter.write (writer.py): one chunk per entity per block
                                     ▼
                              live rerun.RecordingStream ─► viewer (spawn / connect / serve)
                              file rerun.RecordingStream ─► .rrd   (same recording id)

Why a process: in rerun-sdk 0.41 one ``send_columns`` costs 100–250 µs of Python + Rust with
the GIL held, and ``connect_grpc`` / ``spawn`` block for 5–11 s when no viewer answers. Done in
the daemon's loop (or in a thread of it, which holds the same GIL), a flush of ~40 entities
delays ticks by milliseconds. The daemon process never imports rerun: ``consume`` costs one
``array('d')`` pack and one ``send`` per batch, and a writer that is slow, stuck connecting or
dead only makes frames pile up in a bounded buffer and then drop (counted), never blocks.

The writer outlives ``close()`` by a bounded time so a saved ``.rrd`` is completed even when
the daemon exits right after (and when the daemon is SIGKILLed, the writer sees EOF and still
finishes the file). :meth:`RerunTelemetry.wait_closed` waits for it.

Entity paths: three carry the rows, whatever the robot count, so a flush is ~3 chunks (a chunk
per entity; a live viewer takes in a few chunks per frame); robots are instances, in formation
order (``R`` a robot; the leader's series are χ, followers' d, α; legends name each instance)::

    arena/geofence, arena/reference              static: arena rectangle, leader's χ*(t) [m]
    arena/robots                                 Points2D: axle midpoints (x, y), then front points
                                                 χ = (x + l cos θ, y + l sin θ), then the leader's
                                                 χ*(k·h) [m; world frame]; Arrows2D: follower χ → leader χ
    arena/trails                                 recent χ as a line strip per robot
    series                                       every scalar series, one instance each, in groups
                                                 (:mod:`.series`; a view each): leader χ − χ* [m] ± band,
                                                 followers' d − d* [m] / α − α* [rad] ± bands, d, d* [m],
                                                 α, α* [rad], ẑ channel 1 / 2, v [m/s], ω [rad/s],
                                                 leader χ, χ* [m], tick lateness / compute [ms], drops;
                                                 NaN where not finite (a gap)
    faults                                       fault totals (``TelemetrySample.faults``, ~2 Hz),
                                                 one instance per key (e.g. link.R1.dropped_backpressure)
    events                                       safety events (TextLog) at their tick
    formation_graph                              static: who follows whom (GraphNodes/GraphEdges)
    run                                          static: profile, controller, robots (TextDocument)

(:func:`.series.series_index` maps (robot, quantity) to its instance.)

Time lines: ``tick`` (sequence k), ``control_time`` (duration k·h [s]) and ``wall_time``
(timestamp: live, the daemon clock mapped to Unix time; replay, the session's start plus its
daemon clock). Events and fault totals sit at their tick's k·h on every time line.

Modules: target (where to), layout (rows, packing), series (the scalar series), blueprint,
writer (rows → stream, RunLog replay), wire (messages on the socket), child (the writer
process), process (RerunTelemetry), viewer (spawning the native viewer).
"""

from __future__ import annotations

from labctl.telemetry.rerun.blueprint import make_blueprint
from labctl.telemetry.rerun.child import make_sinks, writer_process_main
from labctl.telemetry.rerun.layout import RunLayout, event_tuple, rows_from_runlog
from labctl.telemetry.rerun.process import RerunTelemetry
from labctl.telemetry.rerun.target import RerunTarget
from labctl.telemetry.rerun.writer import RerunWriter, log_runlog, write_in_blocks

__all__ = [
    "RerunTarget",
    "RerunTelemetry",
    "RerunWriter",
    "RunLayout",
    "event_tuple",
    "log_runlog",
    "make_blueprint",
    "make_sinks",
    "rows_from_runlog",
    "write_in_blocks",
    "writer_process_main",
]
