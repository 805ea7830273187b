"""Live Rerun telemetry and replay into Rerun: moved to the package :mod:`labctl.telemetry.rerun`;
this module re-exports its public names for existing importers."""

from labctl.telemetry.rerun import (
    RerunTarget,
    RerunTelemetry,
    RerunWriter,
    RunLayout,
    event_tuple,
    log_runlog,
    make_blueprint,
    make_sinks,
    rows_from_runlog,
    write_in_blocks,
    writer_process_main,
)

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
