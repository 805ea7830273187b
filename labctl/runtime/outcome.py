"""How a run of the daemon ended: its exit code and :class:`RunOutcome`.

Exit codes: 0 the run ended by itself (duration completed, or a stop it was asked for), 3 a
driver could not open or pre-flight failed (nothing moved), 4 a fault in the tick or a task,
130 SIGINT, 143 SIGTERM.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from labctl.runlog import RunLog
from labctl.runtime.safety import SafetyEvent
from labctl.runtime.tick_engine import TickStatsSnapshot

EXIT_OK = 0
EXIT_PREFLIGHT = 3
EXIT_FAULT = 4
EXIT_SIGINT = 130
EXIT_SIGTERM = 143


@dataclass
class RunOutcome:
    """How a run ended: exit code, reason, tick statistics, safety events, the run log."""

    exit_code: int
    reason: str
    stats: TickStatsSnapshot | None
    events: list[SafetyEvent]
    log: RunLog | None
    rejections: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    telemetry_drops: dict[str, int] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    """Every fault counter of the run by flat key (``link.R1.<cause>``, ``pose_source.<cause>``,
    ``safety.<cause>``, ``telemetry.<consumer>.dropped``); zero counts left out."""
    stop_latency_s: float | None = None
    """From the stop request (signal, key, fault, end of duration) to the stop command on every
    link [s, monotonic]; None when nothing requested a stop before the run ended by itself."""
    shutdown_s: float | None = None
    """From the stop request to the end of :meth:`Daemon.run` (links, source, telemetry closed) [s]."""
