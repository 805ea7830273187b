"""Reading sessions back, tolerant of runs that were killed: never modifies the files.

A log cut short (SIGKILL, power loss) has no MCAP footer and may end inside a record; the
reader keeps everything up to the last complete message and says how much was readable.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from orjson import loads
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from labctl.core.kinematics import Pose
from labctl.gcpause import collector_paused
from labctl.profile import Profile, parse_profile
from labctl.runlog import STATUS_CODES, RunLog
from labctl.runtime.ports import PoseFrame
from labctl.session.mcap_scan import ChunkedLog, scan_messages
from labctl.session.recorder import (
    FORMAT,
    FORMAT_VERSION,
    TOPIC_EVENT,
    TOPIC_FRAME,
    TOPIC_TICK,
    TOPIC_TRUTH,
    SessionError,
)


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

    @property
    def duration_s(self) -> float:
        return 0.0 if not self.ticks else (self.ticks[-1]["tick"] + 1) * self.profile.tick_s

    def frame(self, tick: int) -> PoseFrame | None:
        """The pose frame tick ``tick`` read, as the daemon saw it (None if none)."""
        f = self.frames.get(tick)
        if f is None:
            return None
        poses = {b: _pose(p) for b, p in f["poses"].items()}
        return PoseFrame(f["frame_number"], f["receive_time"], poses, f["capture_time"])

    def summary_line(self) -> str:
        readable = f"{len(self.ticks)} ticks ({self.duration_s:.2f} s)"
        if self.truncated:
            return f"truncated log: readable up to tick {self.ticks[-1]['tick'] if self.ticks else '-'}, {readable}; {self.problem}"
        return readable

    def to_runlog(self) -> RunLog:
        """The session's ticks as a RunLog (for metrics and figures)."""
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
    """A recorded [x, y, θ] as a Pose; null (a non-finite value when recorded) reads as NaN."""
    x, y, theta = values
    if type(x) is float and type(y) is float and type(theta) is float:
        return Pose(x, y, theta)
    return Pose(*(math.nan if v is None else float(v) for v in values))


def _log_messages(path: Path) -> Iterator[tuple[str, bytes | memoryview]]:
    """(topic, data) of every message: the fast scanner for labctl's unchunked logs, the
    generic ``mcap`` reader for a chunked one."""
    buf = path.read_bytes()
    scanned = 0
    try:
        for topic, _, data in scan_messages(buf):
            scanned += 1
            yield topic, data
        return
    except ChunkedLog:
        if scanned:
            raise
    channels: dict[int, str] = {}
    for record in StreamReader(io.BytesIO(buf)).records:
        if isinstance(record, Channel):
            channels[record.id] = record.topic
        elif isinstance(record, Message):
            yield channels.get(record.channel_id, "?"), record.data


def read_session(path: str | Path) -> Session:
    """Read a session folder; SessionError (naming what is wrong) if it is not a readable session.

    Every message is decoded, so damage anywhere in the log is found and reported.
    """
    folder = Path(path)
    if folder.is_file() and folder.name in ("log.mcap", "session.json"):
        folder = folder.parent
    meta_path = folder / "session.json"
    if not folder.is_dir():
        raise SessionError(f"{folder}: no such session folder")
    if not meta_path.is_file():
        raise SessionError(f"{folder}: not a labctl session (no session.json)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise SessionError(f"{meta_path}: unreadable session metadata ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SessionError(f"{meta_path}: not a labctl session (format is {meta.get('format') if isinstance(meta, dict) else meta!r})")
    version = meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise SessionError(
            f"{folder}: session format version {version!r} was written by a newer labctl; "
            f"this labctl {meta.get('versions', {}).get('labctl', '?')} reads format versions up to {FORMAT_VERSION} — upgrade labctl"
        )
    try:
        profile = parse_profile(json.loads((folder / "profile.json").read_text()), str(folder / "profile.json"))
    except (OSError, ValueError) as exc:
        raise SessionError(f"{folder}: the recorded profile cannot be read ({exc})") from None
    ticks: list[dict[str, Any]] = []
    frames: dict[int, dict[str, Any]] = {}
    events: list[dict[str, Any]] = []
    truth: dict[int, dict[str, Any]] = {}
    truncated, problem = False, ""
    log_path = folder / "log.mcap"
    if not log_path.is_file():
        raise SessionError(f"{folder}: the session has no log.mcap")
    with collector_paused():
        try:
            for topic, data in _log_messages(log_path):
                record = loads(data)
                if topic == TOPIC_TICK:
                    ticks.append(record)
                elif topic == TOPIC_FRAME:
                    frames[record["tick"]] = record
                elif topic == TOPIC_TRUTH:
                    truth[record["tick"]] = record
                elif topic == TOPIC_EVENT:
                    events.append(record)
        except Exception as exc:  # any decoding failure ends the readable part; keep what came before
            truncated = True
            problem = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
    if not ticks and truncated:
        raise SessionError(f"{log_path}: corrupted log, nothing readable ({problem})")
    return Session(folder, meta, profile, ticks, frames, events, truth, truncated, problem)


def list_sessions(root: str | Path) -> list[tuple[Path, dict[str, Any] | None, str]]:
    """Session folders under ``root`` (newest last) with their metadata, or the reason they are unreadable."""
    root = Path(root)
    out = []
    if not root.is_dir():
        return out
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        meta_path = folder / "session.json"
        if not meta_path.is_file():
            continue
        try:
            out.append((folder, json.loads(meta_path.read_text()), ""))
        except (OSError, ValueError) as exc:
            out.append((folder, None, f"unreadable: {exc}"))
    return out
