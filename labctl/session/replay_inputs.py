"""What a verify feeds the tick, packed; and reading it in a child process while the parent imports.

A bit-for-bit replay needs, per recorded tick, the tick's inputs (tick number, daemon clock,
link states, e-stop requests, extra stops, the pose frame) and the applied commands to compare.
:func:`pack` keeps exactly those from the checked records, as a few lists per tick with the
key tuples (robot and body names) shared: a minute at 200 Hz is ~2 MB of msgpack that decodes
in ~10 ms, where the records' dicts cost ~175 ms to decode and check.

:func:`read_in_child` forks a child that reads and checks the whole log (every record, as
:func:`labctl.session.log_records.read_log_records` does) and sends the packed inputs through
a pipe, so that on two cores the reading overlaps the parent's imports of the tick (numpy, the
profile models, ~150 ms). The child imports nothing heavy and ends with ``os._exit``; if it
cannot be used (no ``fork``, threads running, the child died) the caller reads in process.
Floats cross the pipe as msgpack float64: the same bits.
"""

from __future__ import annotations

import math
import os
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec

from labctl.gcpause import collector_paused
from labctl.session.files import SessionDamaged
from labctl.session.log_records import LogRecords, read_log_records

if TYPE_CHECKING:
    from labctl.runtime.ports import PoseFrame

TickInput = tuple  # (k, now [s], link_up, requests, extra_stops or None, frame or None, recorded applied)
"""One tick's recorded inputs and commands, as :meth:`ReplayInputs.__iter__` gives them."""


@dataclass
class ReplayInputs:
    """The recorded inputs of every readable tick, packed (see the module docstring).

    ``rows``: per tick ``[k, now, link keys, link values, requests, extra stops, applied keys,
    applied pairs, frame]``; a frame is ``None`` or ``[frame_number, receive_time, capture_time,
    pose keys, poses, stamps, capture_on_daemon_clock]``. Keys are indices into ``keys``.
    """

    rows: list[list[Any]] = field(default_factory=list)
    keys: list[Any] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def first_tick(self) -> int | None:
        return self.rows[0][0] if self.rows else None

    @property
    def last_tick(self) -> int | None:
        return self.rows[-1][0] if self.rows else None

    def __iter__(self) -> Iterator[TickInput]:
        """(k, now, link_up, requests, extra_stops, frame, applied) per tick, as the tick takes them."""
        from labctl.runtime.ports import PoseFrame

        keys = self.keys
        new_frame = PoseFrame._make
        for k, now, lk, lv, requests, extra, ak, av, f in self.rows:
            frame = None
            if f is not None:
                number, receive, capture, pk, poses, stamps, odc = f
                frame = new_frame((number, receive, poses_of(keys[pk], poses), capture,
                                   None if stamps is None else body_stamps(stamps), odc))
            yield k, now, dict(zip(keys[lk], lv)), requests, extra, frame, dict(zip(keys[ak], av))


def poses_of(names, values) -> dict:
    """Recorded poses (name → [x, y, θ]) as the tick takes them (name → Pose)."""
    from labctl.core.kinematics import Pose

    make = Pose._make
    return {b: make(p) if None not in p else to_pose(p) for b, p in zip(names, values)}


def to_pose(values: list):
    """A recorded [x, y, θ] as a Pose; null (a non-finite value when recorded) reads as NaN
    (the reader's records hold floats: a recorded integer was read as a float)."""
    from labctl.core.kinematics import Pose

    x, y, theta = values
    if type(x) is float and type(y) is float and type(theta) is float:
        return Pose(x, y, theta)
    return Pose(*(math.nan if v is None else float(v) for v in values))


def body_stamps(stamps: dict[str, Any]) -> dict:
    """A frame record's per-body ``stamps`` as the tick takes them (BodyStamp per body)."""
    from labctl.runtime.ports import BodyStamp

    return {b: BodyStamp(int(n), c, r) for b, (n, c, r) in stamps.items()}


def frame_of(record: dict[str, Any]) -> PoseFrame:
    """A frame record as the PoseFrame the daemon read."""
    from labctl.runtime.ports import PoseFrame

    poses = record["poses"]
    stamps = record.get("stamps")
    return PoseFrame(record["frame_number"], record["receive_time"], poses_of(poses, poses.values()),
                     record["capture_time"], None if stamps is None else body_stamps(stamps),
                     bool(record.get("capture_on_daemon_clock")))


@dataclass
class PackedLog:
    """A log read for a verify: the packed inputs, the safety events and where reading ended."""

    inputs: ReplayInputs
    events: list[dict[str, Any]]
    truncated: bool
    problem: str


def pack(records: LogRecords) -> PackedLog:
    """The inputs a verify uses of checked records (ticks read with or without ``robots``)."""
    index: dict[tuple[str, ...], int] = {}
    keys: list[tuple[str, ...]] = []

    def key_of(names) -> int:
        names = tuple(names)
        i = index.get(names)
        if i is None:
            i = index[names] = len(keys)
            keys.append(names)
        return i

    frames = records.frames
    rows = []
    for rec in records.ticks:
        f = frames.get(rec["tick"])
        if f is not None:
            poses = f["poses"]
            f = [f["frame_number"], f["receive_time"], f["capture_time"], key_of(poses), list(poses.values()),
                 f.get("stamps"), bool(f.get("capture_on_daemon_clock"))]
        link_up, applied = rec["link_up"], rec["applied"]
        rows.append([rec["tick"], rec["now"], key_of(link_up), list(link_up.values()), rec.get("requests", []),
                     rec.get("extra_stops"), key_of(applied), list(applied.values()), f])
    return PackedLog(ReplayInputs(rows, keys), records.events, records.truncated, records.problem)


def read_packed(log_path: Path) -> PackedLog:
    """The log read, checked and packed in this process."""
    records = read_log_records(log_path, inputs_only=True)
    with collector_paused():  # tens of thousands of small lists, no cycles
        return pack(records)


_ERROR = "damaged"
"""First item of a child's reply that carries a SessionDamaged message instead of the log."""


class ChildRead:
    """A log being read by a child process (see :func:`read_in_child`)."""

    def __init__(self, pid: int, fd: int) -> None:
        self.pid, self.fd = pid, fd
        self.status: int | None = None

    def result(self) -> PackedLog | None:
        """The child's packed log (waits for it); None if the child did not deliver one (the
        caller then reads in process). SessionDamaged as the child met it."""
        chunks = []
        try:
            while chunk := os.read(self.fd, 1 << 20):
                chunks.append(chunk)
        finally:
            self._end()
        if self.status != 0:
            return None
        try:
            with collector_paused():
                reply = msgspec.msgpack.decode(b"".join(chunks))
        except msgspec.DecodeError:
            return None
        if reply[0] == _ERROR:
            raise SessionDamaged(reply[1])
        rows, keys, events, truncated, problem = reply
        return PackedLog(ReplayInputs(rows, keys), events, truncated, problem)

    def cancel(self) -> None:
        """Stop the child (its result is not wanted) and reap it."""
        if self.fd >= 0:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self._end()

    def _end(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
            _, status = os.waitpid(self.pid, 0)
            self.status = status


def read_in_child(log_path: Path) -> ChildRead | None:
    """Start reading ``log_path`` in a forked child; None where a child cannot be used (no
    ``fork``, or threads running in this process, which a fork would not carry)."""
    if not hasattr(os, "fork") or threading.active_count() > 1:
        return None
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: read, send, and leave without running the parent's exit handlers
        code = 1
        try:
            os.close(r)
            try:
                packed = read_packed(log_path)
                reply = msgspec.msgpack.encode([packed.inputs.rows, packed.inputs.keys, packed.events,
                                                packed.truncated, packed.problem])
            except SessionDamaged as exc:
                reply = msgspec.msgpack.encode([_ERROR, str(exc)])
            with os.fdopen(w, "wb") as out:
                out.write(reply)
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    return ChildRead(pid, r)
