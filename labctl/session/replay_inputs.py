"""What a verify feeds the tick, packed; and reading it in a child process while the parent imports.

A bit-for-bit replay needs, per recorded tick, the tick's inputs (tick number, daemon clock,
link states, e-stop requests, extra stops, the pose frame) and the applied commands to compare.
:func:`pack` keeps exactly those from the checked records, as a few lists per tick with the
key tuples (robot and body names) shared: a minute at 200 Hz is ~2 MB of msgpack that decodes
in ~10 ms, where the records' dicts cost ~175 ms to decode and check.

:func:`read_in_child` forks a child that reads the log and sends the packed inputs through a
pipe, so that on two cores the reading overlaps the parent's imports of the tick (numpy, the
profile models, ~150 ms). The child first takes a first look that decodes and checks only what
a verify uses (:func:`labctl.session.record_checks.verify_decoder`: no controller state, no
truth; ~100 ms instead of ~150) and sends it at once, marked provisional; then it checks every
record, as :func:`labctl.session.log_records.read_log_records` does, while the parent verifies,
and sends either "whole" (the first look stands: for a log that reads whole both read the same
records) or the fully checked inputs, which the parent then verifies instead. A first look that
finds damage is not sent: the full check's result is. The child imports nothing heavy and ends
with ``os._exit``; where it cannot be used (no ``fork``, threads running, the child died) the
caller reads in process. Floats cross the pipe as msgpack float64: the same bits.
"""

from __future__ import annotations

import math
import os
import signal
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import partial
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
    pose keys, poses, stamps, capture_on_daemon_clock, no null in the poses]``. Keys are indices
    into ``keys``.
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
        """(k, now, link_up, requests, extra_stops, frame, applied) per tick, as the tick takes them
        (applied: robot → (v, ω), tuples as the tick's own)."""
        from labctl.core.kinematics import Pose
        from labctl.runtime.ports import PoseFrame

        keys = self.keys
        # the NamedTuples without their Python-level _make: the decoder checked each pose has 3 values
        new_frame, new_pose = partial(tuple.__new__, PoseFrame), partial(tuple.__new__, Pose)
        for k, now, lk, lv, requests, extra, ak, av, f in self.rows:
            frame = None
            if f is not None:
                number, receive, capture, pk, poses, stamps, odc, finite = f
                frame = new_frame((number, receive, dict(zip(keys[pk], map(new_pose, poses))) if finite
                                   else poses_of(keys[pk], poses), capture,
                                   None if stamps is None else body_stamps(stamps), odc))
            yield k, now, dict(zip(keys[lk], lv)), requests, extra, frame, dict(zip(keys[ak], map(tuple, av)))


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
    """A log read for a verify: the packed inputs, the safety events and where reading ended.
    ``provisional``: from a first look that checked only what a verify uses (the rest is being
    checked: :meth:`ChildRead.confirm`)."""

    inputs: ReplayInputs
    events: list[dict[str, Any]]
    truncated: bool
    problem: str
    provisional: bool = False


def pack(records: LogRecords, provisional: bool = False) -> PackedLog:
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
    with collector_paused():  # tens of thousands of small lists, no cycles
        for rec in records.ticks:
            f = frames.get(rec["tick"])
            if f is not None:
                poses = f["poses"]
                values = list(poses.values())
                f = [f["frame_number"], f["receive_time"], f["capture_time"], key_of(poses), values, f.get("stamps"),
                     bool(f.get("capture_on_daemon_clock")), all(None not in p for p in values)]
            link_up, applied = rec["link_up"], rec["applied"]
            rows.append([rec["tick"], rec["now"], key_of(link_up), list(link_up.values()), rec.get("requests", []),
                         rec.get("extra_stops"), key_of(applied), list(applied.values()), f])
    return PackedLog(ReplayInputs(rows, keys), records.events, records.truncated, records.problem, provisional)


def read_packed(log_path: Path) -> PackedLog:
    """The log read, checked and packed in this process."""
    return pack(read_log_records(log_path, inputs_only=True))


_DAMAGED, _PACKED, _WHOLE = 0, 1, 2
"""Kinds of a child's messages: a SessionDamaged message; a packed log; "the log is whole"."""
_LENGTH = struct.Struct("<Q")  # each message: its length [bytes], then msgpack


def _encode(kind: int, packed: PackedLog | None = None, message: str = "") -> bytes:
    if packed is None:
        body = msgspec.msgpack.encode([kind, message])
    else:
        body = msgspec.msgpack.encode([kind, packed.inputs.rows, packed.inputs.keys, packed.events, packed.truncated,
                                       packed.problem, packed.provisional])
    return _LENGTH.pack(len(body)) + body


class ChildRead:
    """A log being read by a child process (see :func:`read_in_child`): first the packed log
    (:meth:`result`, provisional where the first look found the log whole), then, after a
    provisional one, the verdict of the full check (:meth:`confirm`)."""

    def __init__(self, pid: int, fd: int) -> None:
        self.pid, self.fd = pid, fd
        self.status: int | None = None
        self._reader = os.fdopen(fd, "rb")
        self._first: PackedLog | None = None

    def _next(self) -> list | None:
        """The child's next message, decoded; None if it sent none (it died or ended)."""
        try:
            head = self._reader.read(_LENGTH.size)
            if len(head) < _LENGTH.size:
                return None
            (n,) = _LENGTH.unpack(head)
            body = self._reader.read(n)
            if len(body) < n:
                return None
            with collector_paused():
                return msgspec.msgpack.decode(body)
        except (OSError, ValueError, msgspec.DecodeError):
            return None

    def _packed(self, message: list | None) -> PackedLog | None:
        if message is None:
            self.cancel()
            return None
        if message[0] == _DAMAGED:
            self.cancel()
            raise SessionDamaged(message[1])
        _, rows, keys, events, truncated, problem, provisional = message
        packed = PackedLog(ReplayInputs(rows, keys), events, truncated, problem, provisional)
        if not provisional:
            self.cancel()
        return packed

    def result(self) -> PackedLog | None:
        """The child's packed log (waits for it); None if the child did not deliver one (the
        caller then reads in process). SessionDamaged as the child met it."""
        self._first = self._packed(self._next())
        return self._first

    def confirm(self) -> PackedLog | None:
        """After a provisional :meth:`result`: the packed log that stands once every record is
        checked — that same one when the log is whole, the fully checked one otherwise; None if
        the child did not say (the caller then reads in process)."""
        first = self._first
        if first is None or not first.provisional:
            return first
        message = self._next()
        if message is not None and message[0] == _WHOLE:
            self.cancel()
            first.provisional = False
            return first
        return self._packed(message)

    def cancel(self) -> None:
        """Stop the child (its result is not wanted, or all of it was read) and reap it."""
        if self.status is None:
            try:
                os.kill(self.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self._reader.close()
            _, self.status = os.waitpid(self.pid, 0)


def _child_main(log_path: Path, out) -> None:
    """The child's work: a first look (what a verify uses), sent at once; then the full check,
    and either "whole" or the fully checked log."""
    try:
        first = pack(read_log_records(log_path, inputs_only=True, lean=True), provisional=True)
        if first.truncated:  # damage somewhere: only the full check says where the readable part ends
            out.write(_encode(_PACKED, read_packed(log_path)))
            return
        out.write(_encode(_PACKED, first))
        out.flush()
        full = read_log_records(log_path, inputs_only=True)
        if not full.truncated and len(full.ticks) == len(first.inputs):
            out.write(_encode(_WHOLE))
        else:
            out.write(_encode(_PACKED, pack(full)))
    except SessionDamaged as exc:
        out.write(_encode(_DAMAGED, message=str(exc)))


def read_in_child(log_path: Path) -> ChildRead | None:
    """Start reading ``log_path`` in a forked child; None where a child cannot be used (no
    ``fork``, or Python threads running, which a fork would not carry). The child runs only
    Python, msgspec and zstd; ``labctl replay`` forks it while single-threaded (tested)."""
    if not hasattr(os, "fork") or threading.active_count() > 1:
        return None
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: read, send, and leave without running the parent's exit handlers
        code = 1
        try:
            os.close(r)
            with os.fdopen(w, "wb") as out:
                _child_main(log_path, out)
            code = 0
        finally:
            os._exit(code)
    os.close(w)
    return ChildRead(pid, r)
