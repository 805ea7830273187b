"""Reading sessions back, tolerant of runs that were killed and of damaged files: never modifies them.

A log cut short (SIGKILL, power loss) has no MCAP footer and may end inside a record; the
reader keeps everything up to the last complete, well-formed message and says how much was
readable. session.json and profile.json are read bounded and type-checked (labctl.session.files);
every record is checked for the fields and types the tools use before it is kept, so a damaged
or hand-edited log ends the readable part instead of crashing a replay.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from labctl.session.files import (
    LOG_FILE,
    META_FILE,
    SessionDamaged,
    read_meta,
    read_profile,
    require_regular,
)
from labctl.session.format import STATUS_RECORDING, SessionError, status_of
from labctl.session.log_records import LogRecords, read_log_records
from labctl.session.record_checks import problem as record_problem
from labctl.session.replay_inputs import ChildRead, PackedLog, ReplayInputs, TickInput, frame_of, read_packed

if TYPE_CHECKING:
    from labctl.profile import Profile
    from labctl.runlog import RunLog
    from labctl.runtime.ports import PoseFrame

__all__ = ["Session", "SessionDamaged", "SessionError", "faults_of", "read_session", "session_folder", "session_state"]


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
    """Read with ``inputs_only``: no ticks, frames or truth, only ``inputs`` (see read_session)."""
    inputs: ReplayInputs | None = None
    """The recorded inputs a verify uses, packed (read with ``inputs_only``)."""
    pending: ChildRead | None = None
    """Read ``provisional`` from a child whose full check of the log is still running."""

    def confirmed(self) -> Session:
        """This session once every record of its log is checked: itself when its log reads whole
        (or was already read whole), else the session as the full check reads it (SessionDamaged
        if nothing of it is readable)."""
        child, self.pending = self.pending, None
        if child is None:
            return self
        packed = child.confirm()
        if packed is None:
            packed = read_packed(self.path / LOG_FILE)
        if packed.inputs is self.inputs:
            return self
        return _session_of(self.path, self.meta, self.profile, packed)

    @property
    def tick_count(self) -> int:
        """Readable ticks."""
        return len(self.inputs) if self.inputs is not None else len(self.ticks)

    @property
    def first_tick(self) -> int | None:
        return self.inputs.first_tick if self.inputs is not None else self.ticks[0]["tick"] if self.ticks else None

    @property
    def last_tick(self) -> int | None:
        return self.inputs.last_tick if self.inputs is not None else self.ticks[-1]["tick"] if self.ticks else None

    @property
    def duration_s(self) -> float:
        """Control time [s] the readable ticks span: first to last recorded tick, plus one tick."""
        first, last = self.first_tick, self.last_tick
        return 0.0 if first is None or last is None else (max(last - first, 0) + 1) * self.profile.tick_s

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
        return None if f is None else frame_of(f)

    def tick_inputs(self) -> Iterator[TickInput]:
        """Per readable tick: (k, now [s], link_up, requests, extra_stops, frame, recorded applied
        as robot → (v, ω))."""
        if self.inputs is not None:
            yield from self.inputs
            return
        for rec in self.ticks:
            k = rec["tick"]
            applied = {name: tuple(u) for name, u in rec["applied"].items()}
            yield k, rec["now"], rec["link_up"], rec.get("requests", []), rec.get("extra_stops"), self.frame(k), applied

    def summary_line(self) -> str:
        readable = f"{self.tick_count} ticks ({self.duration_s:.2f} s)"
        recorded = self.recorded_ticks
        if recorded is not None and recorded > self.tick_count:
            readable += f" of {recorded} recorded ({recorded * self.profile.tick_s:.2f} s)"
        if self.truncated:
            last = self.last_tick
            return f"truncated log: readable up to tick {'-' if last is None else last}, {readable}; {self.problem}"
        return readable

    def to_runlog(self) -> RunLog:
        """The session's ticks as a RunLog (for metrics and figures)."""
        if self.inputs_only:
            raise ValueError(f"{self.path}: read with inputs_only, without the controllers' state a run log needs")
        import numpy as np

        from labctl.runlog import STATUS_CODES, RunLog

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


def _malformed(topic: str, rec: object) -> str:
    """What is wrong with a decoded record, as the tools use it ('' if nothing): the rules of
    :mod:`labctl.session.record_checks`, which the reader applies while decoding."""
    return record_problem(topic, rec)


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


def session_folder(path: str | Path) -> Path:
    """The session folder ``path`` names (the folder, or its log.mcap or session.json)."""
    folder = Path(path)
    if folder.is_file() and folder.name in (LOG_FILE, META_FILE):
        folder = folder.parent
    return folder


def read_session(path: str | Path, inputs_only: bool = False, child: ChildRead | None = None,
                 provisional: bool = False) -> Session:
    """Read a session folder. SessionError (exit 2) if it is not a labctl session or was written
    by a newer labctl; SessionDamaged (exit 1) if its files are missing, unreadable or hold no
    tick — each naming the file and, for the log, how much was readable.

    Every message is decoded and checked, so damage anywhere in the log is found and reported.
    With ``inputs_only`` (all a bit-for-bit replay uses) the Session holds the recorded inputs
    packed (``inputs``: :mod:`labctl.session.replay_inputs`) instead of the records; ``child``
    is then the log already being read by :func:`~labctl.session.replay_inputs.read_in_child`
    for this session (its result is taken when it has one, else the log is read here). With
    ``provisional`` the Session may come from the child's first look, before the rest of the
    log is checked: :meth:`Session.confirmed` then gives the session that stands.
    """
    try:
        session = _read(session_folder(path), inputs_only, child, provisional)
    except BaseException:
        if child is not None:
            child.cancel()
        raise
    if session.pending is None and child is not None:
        child.cancel()
    return session


def _read(folder: Path, inputs_only: bool, child: ChildRead | None, provisional: bool) -> Session:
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
    if not inputs_only:
        return _session_of(folder, meta, profile, read_log_records(log_path))
    packed = None if child is None else child.result()
    if packed is not None and packed.provisional and not provisional:
        packed = child.confirm()  # type: ignore[union-attr]
    if packed is None:
        packed = read_packed(log_path)
    session = _session_of(folder, meta, profile, packed)
    if packed.provisional:
        session.pending = child
    return session


def _session_of(folder: Path, meta: dict[str, Any], profile: Profile, log: LogRecords | PackedLog) -> Session:
    """The Session of a log read (records, or packed inputs), with the checks that need session.json."""
    log_path = folder / LOG_FILE
    truncated, problem = log.truncated, log.problem
    n = len(log.inputs) if isinstance(log, PackedLog) else len(log.ticks)
    finalized = meta.get("status") != STATUS_RECORDING
    if not n:
        if truncated:
            raise SessionDamaged(f"{log_path}: corrupted log, nothing readable ({problem})")
        raise SessionDamaged(f"{log_path}: the log holds no ticks (run {session_state(meta)}: {meta.get('reason', 'no reason recorded')})")
    if not truncated and finalized and type(meta.get("ticks")) is int and meta["ticks"] > n:
        truncated, problem = True, f"session.json says {meta['ticks']} ticks were recorded, the log holds {n}"
    if not finalized and truncated:
        problem = f"session never finalised (killed or still running); {problem}"
    if isinstance(log, PackedLog):
        return Session(folder, meta, profile, [], {}, log.events, {}, truncated, problem, True, log.inputs)
    return Session(folder, meta, profile, log.ticks, log.frames, log.events, log.truth, truncated, problem)
