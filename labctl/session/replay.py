"""Replay a session's recorded inputs through the controllers.

``verify``: a fresh ControlTick (controllers + safety supervisor) fed the recorded frames,
link states, clock times and e-stop requests, tick by tick, must reproduce the recorded
applied commands bit for bit; otherwise the first tick and robot that diverge are named.

``what_if``: the same recorded inputs through another profile (other gains, the other
controller). This is open loop — the recorded poses do not react to the new commands — so
it shows what the controller would have commanded and estimated, not how robots would
have moved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Mapping, cast

from labctl.gcpause import collector_paused
from labctl.profile import Profile
from labctl.runtime.control_tick import ControlTick, TickOutput
from labctl.session.reader import Session

if TYPE_CHECKING:
    from labctl.runlog import RunLog


@dataclass(frozen=True)
class Divergence:
    tick: int
    robot: str
    recorded: tuple[float, float] | None
    replayed: tuple[float, float] | None


@dataclass(frozen=True)
class VerifyResult:
    """Ticks and commands compared. Only robots the recorded process computed are compared: a
    supervisor's session holds its agents' commands, which their own sessions verify."""

    ticks: int
    commands: int
    divergence: Divergence | None

    @property
    def identical(self) -> bool:
        return self.divergence is None


def _rerun(session: Session, profile: Profile, progress: Callable[[int, int], None] | None,
           on_tick: Callable[[int, Mapping, TickOutput, ControlTick], bool] | None = None,
           record: bool = True) -> RunLog | None:
    """The recorded inputs through a fresh tick of ``profile``; ``on_tick(k, recorded applied,
    output, tick)`` after each tick (False stops); the run log of the re-run when ``record``."""
    controlled = session.meta.get("controlled")
    tick = ControlTick(profile, controlled, session.meta.get("leader_chain", "full"), session.meta.get("tick_path", "auto"))
    log = None
    if record:
        from labctl.runlog import RunLogBuilder

        log = RunLogBuilder(list(tick.graph.order), dict(tick.graph.leader_of), profile.controller, profile.tick_s)
    total = session.tick_count
    estop, clear, run = tick.supervisor.estop, tick.supervisor.clear, tick.run
    with collector_paused():
        for i, (k, now, link_up, requests, extra_stops, frame, applied) in enumerate(session.tick_inputs()):
            for kind, reason in requests:
                (estop if kind == "estop" else clear)(k, now, reason)
            out = run(k, frame, link_up, now, extra_stops or None)
            if log is not None:
                log.record(out, frame.poses if frame is not None else {})
            if on_tick is not None and not on_tick(k, applied, out, tick):
                break
            if progress is not None and (i % 500 == 0 or i == total - 1):
                progress(i + 1, total)
    if log is None:
        return None
    return log.build({"profile": profile.name, "front_point_l": profile.geometry.front_point_l, "replay_of": str(session.path)})


def verify(session: Session, progress: Callable[[int, int], None] | None = None) -> VerifyResult:
    """Re-run the recorded profile on the recorded inputs; compare applied commands exactly."""
    found: list[Divergence] = []
    ticks = commands = 0
    compared: dict[tuple, int] = {}  # recorded robots (in record order) → how many of them a tick compares

    def compare(k: int, recorded: Mapping, out: TickOutput, tick: ControlTick) -> bool:
        nonlocal ticks, commands
        ticks += 1
        replayed = out.applied
        if type(replayed) is dict and recorded == replayed:  # the same robots and bits (a NaN is never equal)
            names = tuple(recorded)
            n = compared.get(names)
            if n is None:
                n = compared[names] = sum(1 for name in tick.supervisor.robots if name in recorded)
            commands += n
            return True
        for name in tick.supervisor.robots:  # formation order: the first divergent robot is named
            r, p = recorded.get(name), replayed.get(name)
            if r is None and p is None:
                continue
            commands += 1
            if r is None or p is None or r[0] != p[0] or r[1] != p[1]:
                found.append(Divergence(k, name, None if r is None else (r[0], r[1]), p))
                return False
        return True

    _rerun(session, session.profile, progress, compare, record=False)
    return VerifyResult(ticks, commands, found[0] if found else None)


def what_if(session: Session, profile: Profile, progress: Callable[[int, int], None] | None = None) -> RunLog:
    """The recorded inputs through ``profile`` (open loop); returns the what-if run log."""
    return cast("RunLog", _rerun(session, profile, progress))
