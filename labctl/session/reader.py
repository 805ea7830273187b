"""Reading sessions back, tolerant of runs that were killed and of damaged files: never modifies them.

A log cut short (SIGKILL, power loss) has no MCAP footer and may end inside a record; the
reader keeps everything up to the last complete, well-formed message and says how much was
readable. session.json and profile.json are read bounded and type-checked (labctl.session.files);
every record is checked for the fields and types the tools use before it is kept, so a damaged
or hand-edited log ends the readable part instead of crashing a replay.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from labctl.core.kinematics import Pose
from labctl.gcpause import collector_paused
from labctl.profile import Profile
from labctl.runlog import STATUS_CODES, RunLog
from labctl.runtime.ports import BodyStamp, PoseFrame
from labctl.session.files import (
    LOG_FILE,
    META_FILE,
    SessionDamaged,
    read_log_bytes,
    read_meta,
    read_profile,
    require_regular,
)
from labctl.session.format import (
    STATUS_RECORDING,
    TOPIC_EVENT,
    TOPIC_FRAME,
    TOPIC_TICK,
    TOPIC_TRUTH,
    SessionError,
    status_of,
)
from labctl.session.mcap_scan import ChunkedLog, scan_messages
from labctl.session.record_checks import RecordError, decoder, problem

__all__ = ["Session", "SessionDamaged", "SessionError", "read_session", "session_state", "faults_of"]


def session_state(meta: dict[str, Any]) -> str:
    """How the session's run ended, from its (checked) session.json: ``completed``,
    ``interrupted``, ``fault``, ``preflight failed``, ``diverged``, or ``unfinished (recording)``."""
    status = meta.get("status")
    if status == STATUS_RECORDING:
        return "unfinished (recording)"
    if "exit_code" in meta:
        return status_of(meta["exit_code"])
    return str(status or "unknown")


def faults_of(meta: dict[str, Any]) -> dict[str, int]:
    """The fault counts recorded in session.json (cause → count), largest first."""
    faults = meta.get("faults") or {}
    return dict(sorted(faults.items(), key=lambda kv: (-kv[1], kv[0])))


@dataclass
class Session:
    """A session read back: metadata, profile, tick records, frames by tick, events, truth."""

    path: Path
    meta: dict[str, Any]
    profile: Profile
    ticks: list[dict[str, Any]]
    frames: dict[int, dict[str, Any]]
    events: list[dict[str, Any]]
    truth: dict[int, dict[str, Any]] = field(default_factory=dict)
    truncated: bool = False
    problem: str = ""
    inputs_only: bool = False
    """Read with ``inputs_only``: the ticks lack ``robots`` and there is no truth (see read_session)."""

    @property
    def duration_s(self) -> float:
        """Control time [s] the readable ticks span: first to last recorded tick, plus one tick."""
        return 0.0 if not self.ticks else (max(self.ticks[-1]["tick"] - self.ticks[0]["tick"], 0) + 1) * self.profile.tick_s

    @property
    def recorded_ticks(self) -> int | None:
        """Ticks the recorder says it wrote (None if the session was never finalised)."""
        return None if self.meta.get("status") == STATUS_RECORDING else self.meta.get("ticks")

    @property
    def state(self) -> str:
        return session_state(self.meta)

    @property
    def faults(self) -> dict[str, int]:
        return faults_of(self.meta)

    def frame(self, tick: int) -> PoseFrame | None:
        """The pose frame tick ``tick`` read, as the daemon saw it (None if none)."""
        f = self.frames.get(tick)
        if f is None:
            return None
        make = Pose._make
        poses = {b: make(p) if None not in p else _pose(p) for b, p in f["poses"].items()}
        stamps = f.get("stamps")
        if stamps is not None:
            stamps = {b: BodyStamp(int(n), c, r) for b, (n, c, r) in stamps.items()}
        return PoseFrame(
            f["frame_number"], f["receive_time"], poses, f["capture_time"], stamps, bool(f.get("capture_on_daemon_clock"))
        )

    def summary_line(self) -> str:
        readable = f"{len(self.ticks)} ticks ({self.duration_s:.2f} s)"
        recorded = self.recorded_ticks
        if recorded is not None and recorded > len(self.ticks):
            readable += f" of {recorded} recorded ({recorded * self.profile.tick_s:.2f} s)"
        if self.truncated:
            return f"truncated log: readable up to tick {self.ticks[-1]['tick'] if self.ticks else '-'}, {readable}; {self.problem}"
        return readable

    def to_runlog(self) -> RunLog:
        """The session's ticks as a RunLog (for metrics and figures)."""
        if self.inputs_only:
            raise ValueError(f"{self.path}: read with inputs_only, without the controllers' state a run log needs")
        names = list(self.profile.graph().order)
        leader_of = dict(self.profile.graph().leader_of)
        n, r = len(self.ticks), len(names)
        nan = math.nan
        t = np.array([rec["t"] for rec in self.ticks], dtype=float)
        pairs = {k: np.full((n, r, 2), nan) for k in ("command", "u_raw", "measurement", "reference", "error", "z_hat", "disturbance")}
        pose_meas = np.full((n, r, 3), nan)
        pose_true = np.full((n, r, 3), nan)
        status = np.full((n, r), STATUS_CODES["no_data"], dtype=np.int8)
        saturated = np.zeros((n, r), dtype=bool)
        body = {name: self.profile.body_of(name) for name in names}
        for i, rec in enumerate(self.ticks):
            frame = self.frames.get(rec["tick"])
            truth = self.truth.get(rec["tick"])
            for j, name in enumerate(names):
                applied = rec["applied"].get(name)
                if applied is not None:
                    pairs["command"][i, j] = applied
                robot = rec["robots"].get(name)
                if robot is not None:
                    pairs["u_raw"][i, j] = robot["u"]
                    pairs["error"][i, j] = robot["e"]
                    pairs["z_hat"][i, j] = robot["z_hat"]
                    pairs["measurement"][i, j] = robot["meas"]
                    pairs["reference"][i, j] = robot["ref"]
                    status[i, j] = STATUS_CODES.get(robot["status"], STATUS_CODES["no_data"])
                    saturated[i, j] = robot["sat"]
                if frame is not None:
                    pose = frame["poses"].get(name, frame["poses"].get(body[name]))
                    if pose is not None:
                        pose_meas[i, j] = pose
                if truth is not None:
                    if name in truth["poses"]:
                        pose_true[i, j] = truth["poses"][name]
                    if name in truth["disturbances"]:
                        pairs["disturbance"][i, j] = truth["disturbances"][name]
        # between frames, hold the last measured pose so paths stay continuous
        for j in range(r):
            col = pose_meas[:, j, 0]
            idx = np.where(np.isfinite(col), np.arange(n), 0)
            np.maximum.accumulate(idx, out=idx)
            held = pose_meas[idx, j]
            held[~np.isfinite(pose_meas[idx, j, 0])] = nan
            pose_meas[:, j] = held
        return RunLog(
            names=names, leader_of=leader_of, controller=self.profile.controller, tick_s=self.profile.tick_s,
            t=t, pose_true=pose_true, pose_measured=pose_meas, status=status, saturated=saturated,
            meta={"profile": self.profile.name, "session": str(self.path), "front_point_l": self.profile.geometry.front_point_l},
            **pairs,
        )


def _pose(values: list) -> Pose:
    """A recorded [x, y, θ] as a Pose; null (a non-finite value when recorded) reads as NaN
    (the reader's records hold floats: a recorded integer was read as a float)."""
    x, y, theta = values
    if type(x) is float and type(y) is float and type(theta) is float:
        return Pose(x, y, theta)
    return Pose(*(math.nan if v is None else float(v) for v in values))


def _log_messages(path: Path) -> Iterator[tuple[str, bytes | memoryview]]:
    """(topic, data) of every message: the fast scanner for labctl's logs (streamed or
    finalised), the generic ``mcap`` reader for chunks it cannot decompress."""
    buf = read_log_bytes(path.parent) if path.name == LOG_FILE else path.read_bytes()
    scanned = 0
    try:
        for topic, _, data in scan_messages(buf):
            scanned += 1
            yield topic, data
        return
    except ChunkedLog:
        if scanned:
            raise
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    for record in StreamReader(io.BytesIO(buf)).records:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            yield channels.get(record.channel_id, "?"), record.data


def _malformed(topic: str, rec: object) -> str:
    """What is wrong with a decoded record, as the tools use it ('' if nothing): the rules of
    :mod:`labctl.session.record_checks`, which the reader applies while decoding."""
    return problem(topic, rec)


def _check_against_profile(meta: dict[str, Any], profile: Profile) -> None:
    """The fields a replay uses must agree with the recorded profile."""
    robots = set(profile.graph().order)
    for key in ("controlled", "agents"):
        unknown = [r for r in meta.get(key) or [] if r not in robots]
        if unknown:
            raise SessionDamaged(f"{META_FILE}: field {key!r} names {unknown}, which the recorded profile does not have")
    if meta.get("leader_chain", "full") not in ("full", "direct"):
        raise SessionDamaged(f"{META_FILE}: field 'leader_chain' is {meta['leader_chain']!r}, expected 'full' or 'direct'")
    from labctl.runtime.control_tick import PATHS

    if meta.get("tick_path", "auto") not in PATHS:
        raise SessionDamaged(f"{META_FILE}: field 'tick_path' is {meta['tick_path']!r}, expected one of {', '.join(PATHS)}")


_OWN_TOPICS = frozenset({TOPIC_TICK, TOPIC_FRAME, TOPIC_TRUTH, TOPIC_EVENT})


class _Malformed(ValueError):
    """A decoded record does not have the fields and types the tools use."""


def read_session(path: str | Path, inputs_only: bool = False) -> Session:
    """Read a session folder. SessionError (exit 2) if it is not a labctl session or was written
    by a newer labctl; SessionDamaged (exit 1) if its files are missing, unreadable or hold no
    tick — each naming the file and, for the log, how much was readable.

    Every message is decoded and checked, so damage anywhere in the log is found and reported.
    With ``inputs_only`` (all a bit-for-bit replay uses), the ticks' recorded controller state
    (``robots``) and the simulation's truth are decoded and checked but not kept: a minute at
    200 Hz is then about half as many objects to build.
    """
    folder = Path(path)
    if folder.is_file() and folder.name in (LOG_FILE, META_FILE):
        folder = folder.parent
    if not folder.is_dir():
        raise SessionError(f"{folder}: no such session folder")
    if not (folder / META_FILE).exists() and not (folder / LOG_FILE).exists():
        raise SessionError(f"{folder}: not a labctl session (no {META_FILE}, no {LOG_FILE})")
    try:
        meta = read_meta(folder)
        profile = read_profile(folder)
        _check_against_profile(meta, profile)
    except SessionDamaged as exc:
        raise SessionDamaged(f"{folder}: damaged session: {exc}") from None
    log_path = folder / LOG_FILE
    try:
        require_regular(log_path)
    except SessionDamaged as exc:
        raise SessionDamaged(f"{folder}: damaged session: {exc}") from None
    ticks: list[dict[str, Any]] = []
    frames: dict[int, dict[str, Any]] = {}
    events: list[dict[str, Any]] = []
    truth: dict[int, dict[str, Any]] = {}
    truncated, problem = False, ""
    finalized = meta.get("status") != STATUS_RECORDING
    decoders = {topic: decoder(topic).decode for topic in _OWN_TOPICS}
    with collector_paused():
        try:
            for topic, data in _log_messages(log_path):
                decode = decoders.get(topic)
                if decode is None:
                    continue  # the Foxglove view of the formation: derived, not read back
                try:
                    record = decode(data)
                except RecordError as exc:
                    where = f"after tick {ticks[-1]['tick']}" if ticks else "before the first tick"
                    raise _Malformed(f"{topic} record {where}: malformed: {exc}") from None
                if topic == TOPIC_TICK:
                    if inputs_only:
                        del record["robots"]
                    ticks.append(record)
                elif topic == TOPIC_FRAME:
                    frames[record["tick"]] = record
                elif topic == TOPIC_TRUTH:
                    if not inputs_only:
                        truth[record["tick"]] = record
                elif topic == TOPIC_EVENT:
                    events.append(record)
        except Exception as exc:  # any decoding failure ends the readable part; keep what came before
            truncated = True
            if isinstance(exc, _Malformed):
                problem = str(exc)
            else:
                problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not ticks:
        if truncated:
            raise SessionDamaged(f"{log_path}: corrupted log, nothing readable ({problem})")
        raise SessionDamaged(f"{log_path}: the log holds no ticks (run {session_state(meta)}: {meta.get('reason', 'no reason recorded')})")
    if not truncated and finalized and type(meta.get("ticks")) is int and meta["ticks"] > len(ticks):
        truncated, problem = True, f"session.json says {meta['ticks']} ticks were recorded, the log holds {len(ticks)}"
    if not finalized and truncated:
        problem = f"session never finalised (killed or still running); {problem}"
    return Session(folder, meta, profile, ticks, frames, events, truth, truncated, problem, inputs_only)
