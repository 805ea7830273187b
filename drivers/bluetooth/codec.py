"""The Bluetooth serial robot protocol, version 2 (``PROTOCOL.md`` beside this file): pure codec.

Builders (``make_command`` …) return the bytes of one framed message, COBS-stuffed and
0x00-terminated, ready to write; ``StreamDecoder.feed`` takes arbitrary chunks of a byte
stream and returns the valid frames in them, counting what it drops by cause. No I/O here.
Every frame carries the session epoch (``epoch``, u32; 0 = none) and a u32 sequence. The
robot's rules for accepting frames are in ``session.py``. The C twin is ``c/labctl_proto.{h,c}``.
"""

from __future__ import annotations

import binascii
import math
import struct
from enum import IntEnum
from typing import NamedTuple

from labctl.errors import LabctlError

VERSION = 2
BROADCAST_ID = 255
HEADER = struct.Struct("<BBBIIIB")  # version, type, robot id, sequence, sender time [µs], epoch, payload length
CRC = struct.Struct("<H")
MAX_PAYLOAD = 32
MIN_FRAME = HEADER.size + CRC.size  # 18
MAX_FRAME = HEADER.size + MAX_PAYLOAD + CRC.size  # 50
MAX_ENCODED = MAX_FRAME + 1  # COBS adds one code byte per 254 bytes: 51 (delimiter not included)
MAX_WIRE = MAX_ENCODED + 1  # one frame on the wire, with its delimiter: 52
WATCHDOG_S = 0.200  # a robot's motors stop when no COMMAND was accepted for this long
STATUS_PERIOD_S = 0.050  # robots send STATUS at 20 Hz (and at once in answer to a HEARTBEAT)
HEARTBEAT_IDLE_S = 0.050  # the host sends a HEARTBEAT after this long without sending anything

COMMAND_PAYLOAD = struct.Struct("<ff")  # wheel_left, wheel_right [rad/s]
RESUME_PAYLOAD = struct.Struct("<I")  # the robot's challenge, echoed
STATUS_PAYLOAD = struct.Struct("<IIHHiiHBI")

FLAG_LATCHED_STOP = 0x01
FLAG_WATCHDOG_STOP = 0x02
FLAG_LOW_BATTERY = 0x04
FLAG_REJECTED = 0x08

#: Drop causes counted by a decoder (``StreamDecoder.errors``), in the order they are checked.
CAUSES = ("overrun", "cobs", "short", "crc", "version", "oversized", "length", "type")


class FrameType(IntEnum):
    COMMAND = 0x01
    HEARTBEAT = 0x02
    STOP = 0x03
    RESUME = 0x04
    STATUS = 0x81


PAYLOAD_SIZE = {
    FrameType.COMMAND: COMMAND_PAYLOAD.size,
    FrameType.HEARTBEAT: 0,
    FrameType.STOP: 0,
    FrameType.RESUME: RESUME_PAYLOAD.size,
    FrameType.STATUS: STATUS_PAYLOAD.size,
}
_SIZES = {int(t): n for t, n in PAYLOAD_SIZE.items()}


class ProtocolError(LabctlError, ValueError):
    """A value that cannot be put in a frame, or (``FrameError``) a frame that does not decode."""


class FrameError(ProtocolError):
    """A received frame was rejected; ``cause`` is one of :data:`CAUSES`."""

    def __init__(self, cause: str, message: str) -> None:
        super().__init__(f"{cause}: {message}")
        self.cause = cause


class Frame(NamedTuple):
    """One decoded frame: type, robot id, sequence (u32), sender time [µs mod 2³²], session
    epoch (u32, 0 = none), raw payload."""

    type: int
    robot_id: int
    seq: int
    time_us: int
    epoch: int
    payload: bytes = b""
    version: int = VERSION


class Status(NamedTuple):
    """A robot's STATUS payload (see PROTOCOL.md): acknowledgement, counters, encoders [counts],
    battery [mV], flags (``FLAG_*``), and the challenge a RESUME must echo."""

    seq_ack: int
    ack_age_us: int
    rx_count: int
    rx_dropped: int
    encoder_left: int
    encoder_right: int
    battery_mv: int
    flags: int = 0
    challenge: int = 0


# -- COBS --------------------------------------------------------------------------------


def cobs_encode(data: bytes) -> bytes:
    """COBS-stuff ``data`` (no delimiter appended): the result contains no 0x00."""
    out = bytearray()
    blocks = bytes(data).split(b"\x00")
    last = len(blocks) - 1
    for i, block in enumerate(blocks):
        while len(block) >= 254:
            out.append(0xFF)
            out += block[:254]
            block = block[254:]
            if not block and i == last:
                return bytes(out)
        out.append(len(block) + 1)
        out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Undo :func:`cobs_encode`; FrameError('cobs') on a malformed block."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        end = i + code
        if code == 0 or end > n:
            raise FrameError("cobs", f"bad COBS code {code} at byte {i} of {n}")
        block = data[i + 1 : end]
        if 0 in block:
            raise FrameError("cobs", "0x00 inside a COBS block")
        out += block
        if code < 0xFF and end < n:
            out.append(0)
        i = end
    return bytes(out)


# -- frames ------------------------------------------------------------------------------


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF)."""
    return binascii.crc_hqx(data, 0xFFFF)


def pack_frame(
    type: int, robot_id: int, seq: int, time_us: int, epoch: int, payload: bytes = b"", version: int = VERSION
) -> bytes:
    """The unstuffed frame: header, payload and CRC (for tests and tools; see :func:`encode_frame`)."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds the maximum of {MAX_PAYLOAD}")
    try:
        body = HEADER.pack(version, type, robot_id, seq, time_us, epoch, len(payload)) + payload
    except struct.error as exc:
        raise ProtocolError(
            f"header out of range (type={type}, robot_id={robot_id}, seq={seq}, time_us={time_us}, epoch={epoch}): {exc}"
        ) from None
    return body + CRC.pack(crc16(body))


def encode_frame(type: int, robot_id: int, seq: int, time_us: int, epoch: int, payload: bytes = b"") -> bytes:
    """One frame ready for the wire: COBS-stuffed and 0x00-terminated."""
    return cobs_encode(pack_frame(type, robot_id, seq, time_us, epoch, payload)) + b"\x00"


def unpack_frame(raw: bytes) -> Frame:
    """Check and split an unstuffed frame; FrameError naming the cause otherwise."""
    n = len(raw)
    if n < MIN_FRAME:
        raise FrameError("short", f"{n} bytes, a frame has at least {MIN_FRAME}")
    body = raw[:-2]
    (crc,) = CRC.unpack_from(raw, n - 2)
    if crc16(body) != crc:
        raise FrameError("crc", f"CRC 0x{crc:04x} != computed 0x{crc16(body):04x}")
    version, type, robot_id, seq, time_us, epoch, length = HEADER.unpack_from(raw)
    if version != VERSION:
        raise FrameError("version", f"protocol version {version}, expected {VERSION}")
    if length > MAX_PAYLOAD:
        raise FrameError("oversized", f"payload length {length} exceeds {MAX_PAYLOAD}")
    if length != n - MIN_FRAME:
        raise FrameError("length", f"length byte says {length}, frame carries {n - MIN_FRAME}")
    expected = _SIZES.get(type)
    if expected is None:
        raise FrameError("type", f"unknown frame type 0x{type:02x}")
    if length != expected:
        raise FrameError("length", f"type 0x{type:02x} takes {expected} payload bytes, got {length}")
    return Frame(type, robot_id, seq, time_us, epoch, bytes(raw[HEADER.size : n - 2]), version)


def decode_frame(encoded: bytes) -> Frame:
    """Decode one stuffed frame (with or without its trailing 0x00)."""
    if encoded.endswith(b"\x00"):
        encoded = encoded[:-1]
    return unpack_frame(cobs_decode(encoded))


# -- builders (bytes for the wire) -------------------------------------------------------


def make_command(robot_id: int, seq: int, time_us: int, epoch: int, wheel_left: float, wheel_right: float) -> bytes:
    """COMMAND: wheel speeds [rad/s] (float32). Non-finite speeds are refused here."""
    if not (math.isfinite(wheel_left) and math.isfinite(wheel_right)):
        raise ProtocolError(f"wheel speeds must be finite, got ({wheel_left}, {wheel_right})")
    try:
        payload = COMMAND_PAYLOAD.pack(wheel_left, wheel_right)
    except OverflowError:
        raise ProtocolError(f"wheel speeds ({wheel_left}, {wheel_right}) do not fit a float32") from None
    return encode_frame(FrameType.COMMAND, robot_id, seq, time_us, epoch, payload)


def make_heartbeat(robot_id: int, seq: int, time_us: int, epoch: int) -> bytes:
    return encode_frame(FrameType.HEARTBEAT, robot_id, seq, time_us, epoch)


def make_stop(robot_id: int, seq: int, time_us: int, epoch: int) -> bytes:
    return encode_frame(FrameType.STOP, robot_id, seq, time_us, epoch)


def make_resume(robot_id: int, seq: int, time_us: int, epoch: int, challenge: int) -> bytes:
    """RESUME echoing the robot's ``challenge`` (u32) from its latest STATUS."""
    try:
        payload = RESUME_PAYLOAD.pack(challenge)
    except struct.error as exc:
        raise ProtocolError(f"challenge out of range {challenge}: {exc}") from None
    return encode_frame(FrameType.RESUME, robot_id, seq, time_us, epoch, payload)


def make_status(robot_id: int, seq: int, time_us: int, epoch: int, status: Status) -> bytes:
    try:
        payload = STATUS_PAYLOAD.pack(*status)
    except struct.error as exc:
        raise ProtocolError(f"status out of range {status}: {exc}") from None
    return encode_frame(FrameType.STATUS, robot_id, seq, time_us, epoch, payload)


def parse_command(frame: Frame) -> tuple[float, float]:
    """(wheel_left, wheel_right) [rad/s] of a COMMAND frame."""
    return COMMAND_PAYLOAD.unpack(frame.payload)


def parse_resume(frame: Frame) -> int:
    """The challenge a RESUME frame echoes."""
    return RESUME_PAYLOAD.unpack(frame.payload)[0]


def parse_status(frame: Frame) -> Status:
    return Status(*STATUS_PAYLOAD.unpack(frame.payload))


def seq_newer(seq: int, last: int) -> bool:
    """True if u32 ``seq`` comes after ``last`` (serial-number arithmetic, half window)."""
    return 0 < ((seq - last) & 0xFFFFFFFF) < 0x80000000


# -- stream decoding ---------------------------------------------------------------------


class StreamDecoder:
    """Split a byte stream at 0x00 and decode each frame.

    ``feed(chunk)`` returns the valid frames completed by ``chunk``; anything dropped is
    counted in ``errors`` by cause (:data:`CAUSES`) and its latest message kept in
    ``last_error``. Never raises on input.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._overrun = False
        self.frames = 0
        self.errors: dict[str, int] = dict.fromkeys(CAUSES, 0)
        self.last_error: dict[str, str] = {}

    @property
    def dropped(self) -> int:
        return sum(self.errors.values())

    def reset(self) -> None:
        """Forget a partial frame (after reopening a port); the counters stay."""
        self._buf.clear()
        self._overrun = False

    def _drop(self, cause: str, message: str) -> None:
        self.errors[cause] += 1
        self.last_error[cause] = message

    def feed(self, data: bytes) -> list[Frame]:
        frames: list[Frame] = []
        buf = self._buf
        start, n = 0, len(data)
        while start <= n:
            z = data.find(0, start)
            end = n if z < 0 else z
            if not self._overrun:
                buf += data[start:end]
                if len(buf) > MAX_ENCODED:
                    self._overrun = True
                    buf.clear()
                    self._drop("overrun", f"more than {MAX_ENCODED} bytes without a delimiter")
            if z < 0:
                break
            if buf:
                try:
                    frames.append(unpack_frame(cobs_decode(bytes(buf))))
                    self.frames += 1
                except FrameError as exc:
                    self._drop(exc.cause, str(exc))
                buf.clear()
            self._overrun = False
            start = z + 1
        return frames
