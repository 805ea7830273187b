"""The child → parent record format on the frame pipe (stdlib only, little-endian).

Every record is ``u32 payload_length`` followed by the payload; the payload's first byte
is its type:

``F`` frame (one per motion-capture frame)::

    'F' | u64 counter | f64 child_time | u16 n | n × body
    body = u8 name_length | name (UTF-8) | f64 x [m] | f64 y [m] | f64 theta [rad]

  ``counter`` is the child's frame counter (1, 2, 3, … per child process; a gap means the
  child dropped frames because the pipe was full). ``child_time`` is the child's
  ``time.monotonic()`` when ``waitForNextFrame`` returned (CLOCK_MONOTONIC is one clock for
  the whole machine on Linux, so the parent can measure the transport latency with it; it
  is *not* a capture time). A body the mocap could not see has NaN components.

``S`` status::

    'S' | u8 state | message (UTF-8)

  states: CONNECTING (motioncapture imported, ``connect`` called), CONNECTED (``connect``
  returned), WARNING (non-fatal, e.g. ``rigidBodies`` raised for one frame), FATAL (a
  configuration that cannot work; the parent does not restart), ERROR (connection failed
  or lost; the parent restarts the child).

``counter`` is carried as u64 but must fit a signed 64-bit integer (``MAX_COUNTER``), as every
frame number of labctl does (the array tick holds them in int64, the Zenoh codec refuses larger
ones): a frame with a larger counter is refused (:class:`CounterOutOfRange`).

Records are at most ``MAX_RECORD_BYTES``. A frame of up to ``PIPE_BUF`` (4096) bytes is written atomically by one ``write`` on a pipe,
so a non-blocking writer either sends the whole frame or none of it.
"""

from __future__ import annotations

import struct
from typing import Iterable, NamedTuple

from labctl.errors import LabctlError

_LEN = struct.Struct("<I")
_FRAME_HEAD = struct.Struct("<cQdH")
_BODY_VALUES = struct.Struct("<ddd")
_STATUS_HEAD = struct.Struct("<cB")

FRAME = b"F"
STATUS = b"S"

CONNECTING = 1
CONNECTED = 2
WARNING = 3
FATAL = 4
ERROR = 5

STATE_NAMES = {CONNECTING: "connecting", CONNECTED: "connected", WARNING: "warning", FATAL: "fatal", ERROR: "error"}

MAX_NAME_BYTES = 255
MAX_RECORD_BYTES = 64 * 1024
"""Largest record [bytes] either side accepts (a frame of ~2000 bodies with 8-byte names); the
child drops a larger frame, the parent takes a larger length prefix for garbage."""


class WireError(LabctlError, ValueError):
    """A record that does not decode (the parent counts it and restarts the child)."""


class OversizedRecord(WireError):
    """A length prefix over ``MAX_RECORD_BYTES`` (or zero)."""


MAX_COUNTER = 2**63 - 1
"""Largest frame counter accepted (int64, like every frame number in labctl)."""


class CounterOutOfRange(WireError):
    """A frame counter above ``MAX_COUNTER`` (the parent counts it and restarts the child)."""


def _checked_counter(counter: int) -> int:
    if counter > MAX_COUNTER:
        raise CounterOutOfRange(f"frame counter {counter} does not fit a signed 64-bit integer")
    return counter


class FrameRecord(NamedTuple):
    counter: int
    child_time: float
    bodies: tuple[tuple[str, float, float, float], ...]


class StatusRecord(NamedTuple):
    state: int
    message: str


def encode_frame(counter: int, child_time: float, bodies: Iterable[tuple[str, float, float, float]]) -> bytes:
    """One frame record (length prefix included). Names longer than 255 UTF-8 bytes are cut."""
    parts = []
    n = 0
    for name, x, y, theta in bodies:
        raw = name.encode("utf-8")[:MAX_NAME_BYTES]
        parts.append(bytes((len(raw),)) + raw + _BODY_VALUES.pack(x, y, theta))
        n += 1
    payload = _FRAME_HEAD.pack(FRAME, counter, child_time, n) + b"".join(parts)
    return _LEN.pack(len(payload)) + payload


def encode_status(state: int, message: str = "") -> bytes:
    """One status record (length prefix included)."""
    payload = _STATUS_HEAD.pack(STATUS, state) + message.encode("utf-8", "replace")[:4000]
    return _LEN.pack(len(payload)) + payload


def frame_header(payload: bytes | memoryview) -> tuple[int, float]:
    """(counter, child_time) of a frame payload without decoding its bodies; WireError if short."""
    if len(payload) < _FRAME_HEAD.size or bytes(payload[:1]) != FRAME:
        raise WireError(f"frame record of {len(payload)} bytes has no frame header")
    _, counter, child_time, _ = _FRAME_HEAD.unpack_from(payload, 0)
    return _checked_counter(counter), child_time


def decode_payload(payload: bytes | memoryview) -> FrameRecord | StatusRecord:
    """Decode one payload (without its length prefix); WireError if malformed."""
    if len(payload) < 1:
        raise WireError("empty record")
    kind = bytes(payload[:1])
    if kind == FRAME:
        if len(payload) < _FRAME_HEAD.size:
            raise WireError(f"frame record of {len(payload)} bytes is shorter than its header")
        _, counter, child_time, n = _FRAME_HEAD.unpack_from(payload, 0)
        _checked_counter(counter)
        at = _FRAME_HEAD.size
        bodies = []
        for _ in range(n):
            if at >= len(payload):
                raise WireError("frame record truncated in a body name")
            k = payload[at]
            at += 1
            end = at + k
            if end + _BODY_VALUES.size > len(payload):
                raise WireError("frame record truncated in a body")
            name = bytes(payload[at:end]).decode("utf-8", "replace")
            x, y, theta = _BODY_VALUES.unpack_from(payload, end)
            bodies.append((name, x, y, theta))
            at = end + _BODY_VALUES.size
        if at != len(payload):
            raise WireError(f"frame record has {len(payload) - at} trailing bytes")
        return FrameRecord(counter, child_time, tuple(bodies))
    if kind == STATUS:
        if len(payload) < _STATUS_HEAD.size:
            raise WireError("status record shorter than its header")
        _, state = _STATUS_HEAD.unpack_from(payload, 0)
        if state not in STATE_NAMES:
            raise WireError(f"unknown status state {state}")
        return StatusRecord(state, bytes(payload[_STATUS_HEAD.size :]).decode("utf-8", "replace"))
    raise WireError(f"unknown record type {kind!r}")


class RecordReader:
    """Splits a byte stream into payloads: ``feed(bytes)`` then iterate ``records()``."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> None:
        self._buf += data

    def payloads(self) -> list[bytes]:
        """Complete payloads received so far (WireError on an impossible length)."""
        out = []
        buf = self._buf
        at = 0
        while len(buf) - at >= _LEN.size:
            (n,) = _LEN.unpack_from(buf, at)
            if n == 0 or n > MAX_RECORD_BYTES:
                raise OversizedRecord(f"record length {n} outside 1..{MAX_RECORD_BYTES}")
            if len(buf) - at - _LEN.size < n:
                break
            start = at + _LEN.size
            out.append(bytes(buf[start : start + n]))
            at = start + n
        if at:
            del buf[:at]
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)
