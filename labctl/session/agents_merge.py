"""The supervisor's session with its agents' own sessions merged in (``labctl merge SUP AGENT…``).

During a run the supervisor records each agent's robots from the agents' telemetry: the newest
report it has at each of its ticks. While it cannot see an agent (a cut link, a frozen host,
stalls longer than the leader timeout), it keeps recording that agent's last report, which is
not what the agent did. Each agent records every tick of its own robots in its own session,
with the common tick index ``k = (t − start)/h``, so afterwards the two join tick by tick:

* :func:`merge_agents` — the supervisor's session with each agent robot's command, controller
  output and stop reason taken from its agent's record of the same tick (the agent is the
  authority for its robots; ticks it has no record of keep the supervisor's), and the agents'
  events added (``source: agent``, times as control time);
* :class:`BlindSpan` — where the supervisor's record disagreed with the agent's for longer than
  ``min_ticks`` (the leader timeout in ticks): when, and what the agent did then (stop reasons
  by ticks, ticks it moved its robot).

``write_merge`` puts the spans and, for their ticks, the agents' records into
``agents_merged.json`` in the supervisor's folder; :func:`read_merged` reads a supervisor
session back with that file applied.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from labctl.errors import LabctlError
from labctl.session.reader import Session, read_session

MERGE_FILE = "agents_merged.json"
LAG_TICKS = 3
"""The supervisor records a report up to this many ticks old as current (telemetry latency and
the two processes' tick phases): a difference explained by it is not blindness."""
MERGED_FIELDS = ("applied", "robots", "extra_stops")


class MergeError(LabctlError):
    """Sessions that cannot be merged (not a supervisor and its agents of one run)."""


@dataclass(frozen=True)
class BlindSpan:
    """Ticks ``first_tick``…``last_tick`` (control time ``t0``…``t1`` [s]) in which the supervisor's
    record of ``robot`` was not its agent's; what the agent did then."""

    robot: str
    first_tick: int
    last_tick: int
    t0: float
    t1: float
    agent_stops: dict[str, int]
    """Bus stop reason → ticks, as the agent recorded them."""
    agent_moving_ticks: int
    agent_events: dict[str, int]
    """``kind: reason`` → count of the agent's events for the robot in the span (safety stops, resumes)."""


def _same(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is b
    return all(math.isclose(x, y, rel_tol=0.0, abs_tol=1e-12) for x, y in zip(a, b))


def _agent_records(agents: list[Session], supervisor: Session) -> dict[str, dict[int, dict[str, Any]]]:
    """Robot → tick → the agent's own tick record, for every agent robot of the supervisor."""
    expected = set(supervisor.meta.get("agents") or [])
    if supervisor.meta.get("kind") == "agent" or not expected:
        raise MergeError(f"{supervisor.path}: not a supervisor session (no agents recorded)")
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for agent in agents:
        robots = list(agent.meta.get("controlled") or [])
        if agent.meta.get("kind") != "agent" or not robots:
            raise MergeError(f"{agent.path}: not an agent session")
        if agent.profile.name != supervisor.profile.name or set(robots) - expected:
            raise MergeError(f"{agent.path}: agent of {', '.join(robots)} in profile {agent.profile.name!r}, "
                             f"not of this supervisor's run ({supervisor.profile.name!r}, agents {', '.join(sorted(expected))})")
        started, own = supervisor.meta.get("start_unix"), agent.meta.get("start_unix")
        if isinstance(started, (int, float)) and isinstance(own, (int, float)) and abs(started - own) > 1e-3:
            raise MergeError(f"{agent.path}: agent of another run of {agent.profile.name!r} (its tick 0 at Unix time "
                             f"{own:.3f}, this supervisor's at {started:.3f})")
        for robot in robots:
            if robot in out:
                raise MergeError(f"{agent.path}: a second agent session for robot {robot}")
            out[robot] = {t["tick"]: t for t in agent.ticks}
    return out


def blind_spans(supervisor: Session, records: dict[str, dict[int, dict[str, Any]]], min_ticks: int) -> list[BlindSpan]:
    """Spans of at least ``min_ticks`` ticks where the supervisor's recorded command of a robot
    matched none of its agent's last ``LAG_TICKS`` + 1 commands (see the module docstring)."""
    spans: list[BlindSpan] = []
    for robot, own in records.items():
        run: list[dict[str, Any]] = []
        for tick in supervisor.ticks + [None]:
            blind = False
            if tick is not None and tick["tick"] in own:
                seen = tick["applied"].get(robot)
                blind = not any(_same(seen, own[k]["applied"].get(robot))
                                for k in range(tick["tick"] - LAG_TICKS, tick["tick"] + 1) if k in own)
            if blind:
                run.append(tick)
                continue
            if len(run) >= min_ticks:
                mine = [own[t["tick"]] for t in run]
                stops = Counter(r for t in mine if (r := (t.get("extra_stops") or {}).get(robot)))
                moving = sum(1 for t in mine if t["applied"].get(robot) not in (None, [0.0, 0.0]))
                spans.append(BlindSpan(robot, run[0]["tick"], run[-1]["tick"], run[0]["t"], run[-1]["t"], dict(stops), moving, {}))
            run = []
    return sorted(spans, key=lambda s: (s.first_tick, s.robot))


def _merge_ticks(supervisor: Session, records: dict[str, dict[int, dict[str, Any]]],
                 only: dict[str, set[int]] | None = None) -> list[dict[str, Any]]:
    ticks = []
    for tick in supervisor.ticks:
        k = tick["tick"]
        merged = tick
        for robot, own in records.items():
            rec = own.get(k)
            if rec is None or (only is not None and k not in only.get(robot, ())):
                continue
            if merged is tick:
                merged = {**tick, **{f: dict(tick.get(f) or {}) for f in MERGED_FIELDS}}
            for f in MERGED_FIELDS:
                value = (rec.get(f) or {}).get(robot)
                if value is None:
                    merged[f].pop(robot, None)
                else:
                    merged[f][robot] = value
        ticks.append(merged)
    return ticks


def _agent_events(records: dict[str, dict[int, dict[str, Any]]], agents: list[Session]) -> list[dict[str, Any]]:
    """The agents' events on the supervisor's time axis (control time of their tick)."""
    out = []
    for agent in agents:
        own = {t["tick"]: t["t"] for t in agent.ticks}
        for e in agent.events:
            out.append({**e, "time_s": own.get(e["tick"], e["tick"] * agent.profile.tick_s), "source": "agent"})
    return out


def merge_agents(supervisor: Session, agents: list[Session]) -> tuple[Session, list[BlindSpan]]:
    """The supervisor's session with its agents' records merged in, and where it had been blind."""
    records = _agent_records(agents, supervisor)
    min_ticks = max(1, math.ceil(supervisor.profile.agents.leader_timeout_s / supervisor.profile.tick_s))
    spans = [replace(span, agent_events=dict(Counter(
        f"{e['kind']}: {e['reason']}" for a in agents for e in a.events
        if e.get("robot") == span.robot and span.robot in a.meta["controlled"] and span.first_tick <= e["tick"] <= span.last_tick
    ))) for span in blind_spans(supervisor, records, min_ticks)]
    events = sorted(supervisor.events + _agent_events(records, agents), key=lambda e: (e["tick"], e.get("source", "")))
    return replace(supervisor, ticks=_merge_ticks(supervisor, records), events=events), spans


def write_merge(supervisor_path: str | Path, agent_paths: list[str | Path]) -> tuple[Path, list[BlindSpan]]:
    """Merge and write ``agents_merged.json`` in the supervisor's folder: the agents' sessions,
    the blind spans and, for their ticks, each agent's record of its robot."""
    supervisor = read_session(supervisor_path)
    agents = [read_session(p) for p in agent_paths]
    records = _agent_records(agents, supervisor)
    _, spans = merge_agents(supervisor, agents)
    rows = {s.robot: [] for s in spans}
    for s in spans:
        own = records[s.robot]
        rows[s.robot] += [{"tick": k, **{f: (own[k].get(f) or {}).get(s.robot) for f in MERGED_FIELDS}}
                          for k in range(s.first_tick, s.last_tick + 1) if k in own]
    out = supervisor.path / MERGE_FILE
    text = json.dumps({
        "agents": {a.meta["controlled"][0] if len(a.meta["controlled"]) == 1 else ",".join(a.meta["controlled"]): str(a.path)
                   for a in agents},
        "lag_ticks": LAG_TICKS,
        "blind_spans": [asdict(s) for s in spans],
        "agent_ticks": rows,
    }, indent=1)
    try:
        out.write_text(text)
    except OSError as exc:
        raise MergeError(f"cannot write {out}: {exc.strerror or exc}") from None
    return out, spans


def read_merged(path: str | Path) -> Session:
    """A supervisor session read back with its ``agents_merged.json`` applied (as recorded, if none)."""
    session = read_session(path)
    merged = session.path / MERGE_FILE
    if not merged.is_file():
        return session
    data = json.loads(merged.read_text())
    records = {robot: {row["tick"]: {f: {robot: row[f]} for f in MERGED_FIELDS if row[f] is not None} | {"tick": row["tick"]}
                       for row in rows} for robot, rows in data["agent_ticks"].items()}
    return replace(session, ticks=_merge_ticks(session, records))
