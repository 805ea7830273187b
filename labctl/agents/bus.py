"""The agents' keys on Zenoh: liveliness, telemetry, experiment control (see drivers/zenoh_bus/KEYS.md).

| key | who | payload |
|---|---|---|
| ``labctl/<lab>/agent/<robot>/alive`` | each agent | liveliness token |
| ``labctl/<lab>/agent/<robot>/telemetry`` | each agent, every tick | JSON: robot, tick, t, hlc (Zenoh HLC, ns), lateness, compute, applied [v, ω], u, e, z_hat, meas, ref, status, sat, stopped (reasons: bus stops and the supervisor's, resume hold included), holding (true while in its resume hold: no reason left; not in batches), pose [x, y, θ] |
| ``labctl/<lab>/agent/<robot>/batch`` | an agent process of several robots, every tick | JSON: {"batch": [telemetry, …]}: the telemetry messages of its robots that no other agent process follows, ``<robot>`` the first (one put and one receive per tick instead of one per robot) |
| ``labctl/<lab>/control`` | the supervisor | JSON: {"run": bool, "reason": str} — start / stop of the experiment |

Every message carries its sender's tick and a Zenoh HLC timestamp (``session.new_timestamp()``,
as integer nanoseconds since the Unix epoch) that a receiver compares with its own HLC. Zenoh callbacks run on Zenoh's threads;
they only store into plain attributes that the tick reads (no loop calls per sample).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any, Mapping

import orjson

NS_PER_S = 1e9
TELEMETRY_MAX_BYTES = 4096
"""Largest telemetry message [bytes] read (a batch: this per robot); a real one is ~500 bytes.
Larger payloads are dropped unread (``OVERSIZED``), before any parsing on Zenoh's thread."""
UNKNOWN_ROBOT = "telemetry from unknown robot"
UNKNOWN_BATCH_ROBOT = "telemetry batch from unknown robot"
OVERSIZED = "oversized telemetry payload"


def agent_alive_key(lab: str, robot: str) -> str:
    return f"labctl/{lab}/agent/{robot}/alive"


def agent_telemetry_key(lab: str, robot: str) -> str:
    return f"labctl/{lab}/agent/{robot}/telemetry"


def agent_batch_key(lab: str, robot: str) -> str:
    """Key of an agent process's telemetry batch, named by its first robot."""
    return f"labctl/{lab}/agent/{robot}/batch"


def control_key(lab: str) -> str:
    return f"labctl/{lab}/control"


def robot_of_key(key: object) -> str:
    """The ``<robot>`` chunk of an agent key (``labctl/<lab>/agent/<robot>/…``), "" if none."""
    parts = str(key).split("/")
    return parts[3] if len(parts) > 3 else ""


def hlc_seconds(hlc_ns: int) -> float:
    """An HLC timestamp [ns since the Unix epoch] as seconds."""
    return hlc_ns / NS_PER_S


@dataclass
class DropCounter:
    """Dropped messages by cause; each cause is reported once (``new_causes``). Causes are
    fixed strings (never a name from a key or payload: a peer would grow this without bound)."""

    counts: dict[str, int] = field(default_factory=dict)
    _unreported: list[str] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def drop(self, cause: str) -> None:
        with self._lock:
            n = self.counts.get(cause, 0) + 1
            self.counts[cause] = n
            if n == 1:
                self._unreported.append(cause)

    def new_causes(self) -> list[str]:
        with self._lock:
            out, self._unreported = self._unreported, []
        return out


class DropFaults:
    """A telemetry consumer that takes no samples (``queue_length`` 0) and offers a
    :class:`DropCounter`'s counts as ``<name>.<cause>`` fault counts: how a node's bus drops
    reach the run's faults table and session.json (the daemon totals its consumers' counts)."""

    queue_length = 0

    def __init__(self, name: str, drops: DropCounter) -> None:
        self.name = name
        self.drops = drops

    def consume(self, samples, dropped: int) -> None:
        """Nothing: no sample ever reaches it."""

    def close(self) -> None:
        """Nothing to close."""

    def fault_counts(self) -> dict[str, int]:
        with self.drops._lock:
            counts = dict(self.drops.counts)
        return {f"{self.name}.{cause}": n for cause, n in counts.items()}


@dataclass
class AgentReport:
    """The newest telemetry of one agent, as received."""

    robot: str
    tick: int
    hlc: int
    received_hlc: int
    data: dict[str, Any]


def decode_telemetry(
    payload: bytes,
    key_robot: str,
    known: set[str],
    last_tick: Mapping[str, int],
    local_hlc: int,
    future_tolerance_s: float,
    drops: DropCounter,
) -> AgentReport | None:
    """Validate one agent telemetry message; None (and a counted drop) when it must not be used."""
    if key_robot not in known:
        drops.drop(UNKNOWN_ROBOT)
        return None
    if len(payload) > TELEMETRY_MAX_BYTES:
        drops.drop(OVERSIZED)
        return None
    try:
        data = orjson.loads(payload)
    except orjson.JSONDecodeError:
        drops.drop("undecodable telemetry payload")
        return None
    return _checked_report(data, key_robot, last_tick, local_hlc, future_tolerance_s, drops)


def _checked_report(data: Any, robot: str, last_tick: Mapping[str, int], local_hlc: int, future_tolerance_s: float,
                    drops: DropCounter) -> AgentReport | None:
    """One robot's decoded telemetry dict checked (shape, HLC, tick order, finite numbers)."""
    if not isinstance(data, dict) or data.get("robot") != robot or not isinstance(data.get("tick"), int):
        drops.drop("telemetry of the wrong shape")
        return None
    hlc = data.get("hlc")
    if not isinstance(hlc, int):
        drops.drop("telemetry without an HLC timestamp")
        return None
    if hlc_seconds(hlc) - hlc_seconds(local_hlc) > future_tolerance_s:
        drops.drop("telemetry timestamp from the future")
        return None
    previous = last_tick.get(robot)
    if previous is not None and data["tick"] <= previous:
        drops.drop("telemetry tick went backwards")
        return None
    for name in ("applied", "u", "e", "z_hat"):
        value = data.get(name)
        if value is not None and not (isinstance(value, list) and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)):
            drops.drop(f"telemetry field {name!r} not a list of finite numbers")
            return None
    return AgentReport(robot, data["tick"], hlc, local_hlc, data)


def decode_batch(
    payload: bytes,
    key_robot: str,
    known: set[str],
    last_tick: Mapping[str, int],
    local_hlc: int,
    future_tolerance_s: float,
    drops: DropCounter,
) -> list[AgentReport]:
    """Validate one agent process's telemetry batch (``{"batch": [message, …]}``, the first
    message the key's robot, every robot known and once, at most ``len(known)`` messages); each
    message is checked as :func:`decode_telemetry` checks one, and a bad one is dropped and
    counted alone. The valid reports, in order."""
    if key_robot not in known:
        drops.drop(UNKNOWN_BATCH_ROBOT)
        return []
    if len(payload) > TELEMETRY_MAX_BYTES * len(known):
        drops.drop(OVERSIZED)
        return []
    try:
        data = orjson.loads(payload)
    except orjson.JSONDecodeError:
        drops.drop("undecodable telemetry payload")
        return []
    items = data.get("batch") if isinstance(data, dict) else None
    if not isinstance(items, list) or not items or not isinstance(items[0], dict) or items[0].get("robot") != key_robot:
        drops.drop("telemetry batch of the wrong shape")
        return []
    if len(items) > len(known):
        drops.drop("telemetry batch longer than the agents' robots")
        return []
    reports: list[AgentReport] = []
    seen: set[str] = set()
    for item in items:
        robot = item.get("robot") if isinstance(item, dict) else None
        if robot not in known or robot in seen:
            drops.drop("telemetry batch item of an unknown or repeated robot")
            continue
        seen.add(robot)
        report = _checked_report(item, robot, last_tick, local_hlc, future_tolerance_s, drops)
        if report is not None:
            reports.append(report)
    return reports


UNDECLARE_TIMEOUT_S = 0.1
"""Undeclaring a node's Zenoh entities at close may take this long [s]; then the session is
marked stuck and left to its pool."""


async def release_node_session(context: Any, options: Any, session: Any, declared: list[Any], drops: DropCounter,
                               what: str) -> None:
    """Close one node's use of a pooled Zenoh session: undeclare its entities (bounded; a stuck
    session is marked and skipped) and release the session to its pool."""
    from labctl.drivers.zenoh_bus.session import CallTimedOut, bounded_call, pool_of

    if session is None:
        return
    pool = pool_of(context.shared)
    if not pool.is_stuck(session):
        try:
            await bounded_call(lambda: undeclare_all(declared), UNDECLARE_TIMEOUT_S, f"{what} undeclare")
        except CallTimedOut:
            drops.drop("undeclare timed out at close")
            pool.mark_stuck(session)
    await pool.release(options)


def undeclare_all(declared: list[Any]) -> None:
    """Undeclare Zenoh entities newest first and forget them; a failure on a closing session is ignored
    so it cannot hide how the run ended."""
    for item in reversed(declared):
        try:
            item.undeclare()
        except Exception:  # noqa: BLE001 - see docstring
            pass
    declared.clear()


def telemetry_payload(robot: str, hlc: int, sample, holding: bool | None = None) -> dict[str, Any]:
    """One robot's part of an agent tick (a TelemetrySample of its own daemon) as its telemetry
    message: only that robot's command, pose and stop reasons; ``holding``: it is in its resume
    hold this tick (listed stopped with the reasons of its stop, none of them holds any more),
    given on a robot's own key (another agent process follows it), not in batches."""
    out = sample.out
    res = out.results.get(robot)
    pose = out.fresh.get(robot)
    applied = out.applied.get(robot, (0.0, 0.0))
    payload: dict[str, Any] = {
        "robot": robot,
        "tick": sample.tick,
        "t": sample.time_s,
        "hlc": hlc,
        "lateness": sample.lateness_s if math.isfinite(sample.lateness_s) else None,
        "compute": sample.compute_s if math.isfinite(sample.compute_s) else None,
        "applied": [applied[0], applied[1]],
        "pose": None if pose is None else [pose[0], pose[1], pose[2]],
        "stopped": sorted({*filter(None, [(sample.extra_stops or {}).get(robot)]), *out.stopped.get(robot, ())}),
    }
    if holding is not None:
        payload["holding"] = holding
    if res is not None:
        o = res.output
        payload.update(
            u=list(o.u), e=list(o.e), z_hat=list(o.z_hat), meas=list(res.measurement), ref=list(o.reference),
            status=o.status, sat=res.saturated,
        )
    return payload


def encode_telemetry(robot: str, hlc: int, sample, holding: bool | None = None) -> bytes:
    """:func:`telemetry_payload` as the payload of ``agent/<robot>/telemetry``."""
    return orjson.dumps(telemetry_payload(robot, hlc, sample, holding))


def encode_batch(robots: list[str], hlc: int, sample) -> bytes:
    """Several robots' telemetry of one agent tick in one message (``agent/<robots[0]>/batch``)."""
    return orjson.dumps({"batch": [telemetry_payload(robot, hlc, sample) for robot in robots]})
