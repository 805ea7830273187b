"""Bluetooth serial protocol codec: exact bytes, properties, faults, and the C codec byte for byte."""

from __future__ import annotations

import random
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose
from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.codec import FrameType, Status
from labctl.drivers.bluetooth.emulator import EmulatedRobot

C_DIR = Path(codec.__file__).parent / "c"


def crc_ccitt_false(data: bytes) -> int:
    """Bitwise reference CRC-16/CCITT-FALSE, independent of binascii."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


# -- exact bytes -------------------------------------------------------------------------


def test_crc_check_value():
    assert codec.crc16(b"123456789") == 0x29B1 == crc_ccitt_false(b"123456789")


@pytest.mark.parametrize(
    "raw, stuffed",
    [
        ("00", "0101"),
        ("0000", "010101"),
        ("001100", "01021101"),
        ("11220033", "0311220233"),
        ("11223344", "0511223344"),
        ("11000000", "02110101 01"),
        (bytes(range(1, 255)).hex(), "ff" + bytes(range(1, 255)).hex()),
        ("00" + bytes(range(1, 255)).hex(), "01ff" + bytes(range(1, 255)).hex()),
        (bytes(range(1, 256)).hex(), "ff" + bytes(range(1, 255)).hex() + "02ff"),
        (bytes(range(2, 256)).hex() + "00", "ff" + bytes(range(2, 256)).hex() + "0101"),
    ],
)
def test_cobs_reference_vectors(raw, stuffed):
    raw, stuffed = bytes.fromhex(raw), bytes.fromhex(stuffed.replace(" ", ""))
    assert codec.cobs_encode(raw) == stuffed
    assert codec.cobs_decode(stuffed) == raw


def test_command_frame_exact_bytes():
    frame = codec.make_command(robot_id=1, seq=5, time_us=1000, wheel_left=1.0, wheel_right=-1.0)
    body = bytes([1, 0x01, 1]) + b"\x05\x00" + b"\xe8\x03\x00\x00" + b"\x08" + b"\x00\x00\x80\x3f" + b"\x00\x00\x80\xbf"
    assert crc_ccitt_false(body) == 0x2DAB
    assert codec.pack_frame(FrameType.COMMAND, 1, 5, 1000, body[10:]) == body + b"\xab\x2d"
    assert frame == bytes.fromhex("05010101 05 03e803 01 0208 01 03803f 01 0580bfab2d 00".replace(" ", ""))


@pytest.mark.parametrize(
    "make, type, crc, wire",
    [
        (codec.make_heartbeat, 2, 0xDB32, "0a01020702010d0c0b0a0332db00"),
        (codec.make_stop, 3, 0x3011, "0a01030702010d0c0b0a03113000"),
        (codec.make_resume, 4, 0x81BA, "0a01040702010d0c0b0a03ba8100"),
    ],
)
def test_empty_frames_exact_bytes(make, type, crc, wire):
    # version 1, type, robot 7, seq 0x0102, time 0x0A0B0C0D, length 0 (the one zero: code 0x03 after it)
    body = bytes([1, type, 7, 0x02, 0x01, 0x0D, 0x0C, 0x0B, 0x0A, 0])
    assert crc_ccitt_false(body) == crc
    assert make(7, 0x0102, 0x0A0B0C0D) == bytes.fromhex(wire)


def test_status_frame_exact_payload():
    status = Status(seq_ack=0xBEEF, ack_age_us=1234, rx_count=7, rx_dropped=2, encoder_left=-5, encoder_right=70000, battery_mv=7400, flags=0x03)
    frame = codec.decode_frame(codec.make_status(2, 9, 42, status))
    assert frame.payload == bytes.fromhex("efbe" "d2040000" "0700" "0200" "fbffffff" "70110100" "e81c" "03")
    assert codec.parse_status(frame) == status


def test_builders_refuse_values_that_do_not_fit():
    with pytest.raises(codec.ProtocolError, match="finite"):
        codec.make_command(1, 0, 0, float("nan"), 0.0)
    with pytest.raises(codec.ProtocolError, match="float32"):
        codec.make_command(1, 0, 0, 1e39, 0.0)
    with pytest.raises(codec.ProtocolError, match="robot_id=256"):
        codec.make_heartbeat(256, 0, 0)
    with pytest.raises(codec.ProtocolError, match="exceeds"):
        codec.encode_frame(FrameType.STATUS, 1, 0, 0, bytes(33))


# -- bad input: dropped, counted by cause ------------------------------------------------


def _stuff(raw: bytes) -> bytes:
    return codec.cobs_encode(raw) + b"\x00"


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<H", codec.crc16(body))


GOOD = codec.make_heartbeat(1, 1, 1)
BAD_INPUTS = {
    "cobs": b"garbage\x00",
    "short": _stuff(b"\x01\x02\x03"),
    "crc": _stuff(codec.pack_frame(FrameType.HEARTBEAT, 1, 1, 1)[:-1] + b"\x00"),
    "version": _stuff(_with_crc(bytes([2, 2, 1, 0, 0, 0, 0, 0, 0, 0]))),
    "oversized": _stuff(_with_crc(bytes([1, 1, 1, 0, 0, 0, 0, 0, 0, 200]) + bytes(8))),
    "length": _stuff(_with_crc(bytes([1, 1, 1, 0, 0, 0, 0, 0, 0, 4]) + bytes(4))),
    "type": _stuff(_with_crc(bytes([1, 0x42, 1, 0, 0, 0, 0, 0, 0, 0]))),
    "overrun": b"\x01" * 200 + b"\x00",
}


@pytest.mark.parametrize("cause", sorted(BAD_INPUTS))
def test_bad_frames_are_dropped_and_counted_by_cause(cause):
    decoder = codec.StreamDecoder()
    frames = decoder.feed(GOOD + BAD_INPUTS[cause] + GOOD)
    assert len(frames) == 2
    assert decoder.errors == {c: int(c == cause) for c in codec.CAUSES}
    assert cause in decoder.last_error


def test_lone_delimiters_are_not_errors():
    decoder = codec.StreamDecoder()
    assert len(decoder.feed(b"\x00\x00" + GOOD + b"\x00")) == 1
    assert decoder.dropped == 0


# -- properties --------------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
headers = st.tuples(st.integers(0, 255), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF))
statuses = st.builds(
    Status,
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFFFFFF),
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(0, 0xFFFF),
    st.integers(0, 255),
)


@st.composite
def wire_frames(draw) -> bytes:
    robot_id, seq, time_us = draw(headers)
    kind = draw(st.sampled_from(list(FrameType)))
    if kind == FrameType.COMMAND:
        return codec.make_command(robot_id, seq, time_us, draw(f32), draw(f32))
    if kind == FrameType.STATUS:
        return codec.make_status(robot_id, seq, time_us, draw(statuses))
    return codec.encode_frame(kind, robot_id, seq, time_us)


@given(headers, f32, f32)
def test_command_round_trip(header, left, right):
    frame = codec.decode_frame(codec.make_command(*header, left, right))
    assert (frame.type, frame.robot_id, frame.seq, frame.time_us) == (FrameType.COMMAND, *header)
    assert codec.parse_command(frame) == (left, right)


@given(headers, statuses)
def test_status_round_trip(header, status):
    assert codec.parse_status(codec.decode_frame(codec.make_status(*header, status))) == status


@given(st.binary(max_size=600))
def test_cobs_round_trip(data):
    stuffed = codec.cobs_encode(data)
    assert 0 not in stuffed
    assert len(stuffed) <= len(data) + len(data) // 254 + 1
    assert codec.cobs_decode(stuffed) == data


@given(st.lists(wire_frames(), min_size=1, max_size=8), st.binary(max_size=120), st.data())
@settings(max_examples=200)
def test_stream_resynchronises_after_garbage_in_any_chunking(frames, garbage, data):
    stream = garbage + b"\x00" + b"".join(frames)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=10)))
    decoder = codec.StreamDecoder()
    got = []
    for a, b in zip([0, *cuts], [*cuts, len(stream)]):
        got += decoder.feed(stream[a:b])
    assert got[-len(frames) :] == [codec.decode_frame(f) for f in frames]
    assert len(got) == len(frames)  # random garbage never forms a frame with a valid CRC


@st.composite
def corrupted_streams(draw):
    frames = draw(st.lists(wire_frames(), min_size=3, max_size=6))
    victim = draw(st.integers(0, len(frames) - 1))
    frame = bytearray(frames[victim])
    where = draw(st.integers(0, len(frame) - 1))
    fault = draw(st.sampled_from(["flip", "drop", "duplicate"]))
    if fault == "flip":
        frame[where] ^= 1 << draw(st.integers(0, 7))
    elif fault == "drop":
        del frame[where]
    else:
        frame.insert(where, frame[where])
    return frames, victim, bytes(frame), fault, where == len(frames[victim]) - 1


@given(corrupted_streams())
@settings(max_examples=300)
def test_flipped_dropped_duplicated_bytes_never_yield_a_changed_frame(case):
    frames, victim, corrupted, fault, at_delimiter = case
    # a live line always brings a later delimiter: end with one so a corrupted last frame completes
    stream = b"".join(frames[:victim]) + corrupted + b"".join(frames[victim + 1 :]) + b"\x00"
    decoder = codec.StreamDecoder()
    got = decoder.feed(stream)
    originals = [codec.decode_frame(f) for f in frames]
    assert all(frame in originals for frame in got)
    harmless = at_delimiter and (fault == "duplicate" or (fault == "drop" and victim == len(frames) - 1))
    if harmless:  # a doubled delimiter, or the last one dropped and brought by the next frame
        assert got == originals
    else:
        assert decoder.dropped >= 1
        assert len(got) < len(frames)


def test_corrupted_commands_never_move_the_robot():
    robot = EmulatedRobot(1, "R1", Pose(0.0, 0.0, 0.0))
    rng = random.Random(4)
    robot.receive(codec.make_resume(1, 0, 0), 0.0)
    for seq in range(1, 300):
        frame = bytearray(codec.make_command(1, seq, 0, 10.0, 10.0))
        i = rng.randrange(len(frame) - 1)
        fault = rng.choice(["flip", "drop", "duplicate"])
        if fault == "flip":
            frame[i] ^= 1 << rng.randrange(8)
        elif fault == "drop":
            del frame[i]
        else:
            frame.insert(i, frame[i])
        robot.receive(bytes(frame) + b"\x00", seq * 0.005)
        robot.step(seq * 0.005)
    assert robot.commands_applied == 0
    assert robot.pose() == Pose(0.0, 0.0, 0.0)
    assert robot.decoder.dropped >= 299


# -- robot behaviour (pure, in robot time) -----------------------------------------------


def _drive(robot: EmulatedRobot, seq: int, t: float, left: float = 5.0, right: float = 5.0) -> None:
    robot.receive(codec.make_command(robot.robot_id, seq, 0, left, right), t)


def test_robot_boots_latched_and_stop_latches_until_resume():
    robot = EmulatedRobot(3)
    _drive(robot, 1, 0.0)
    assert robot.target == (0.0, 0.0) and robot.flags & codec.FLAG_LATCHED_STOP
    robot.receive(codec.make_resume(3, 2, 0), 0.0)
    _drive(robot, 3, 0.0)
    assert robot.target == (5.0, 5.0)
    robot.receive(codec.make_stop(3, 4, 0), 0.01)
    _drive(robot, 5, 0.02)
    assert robot.target == (0.0, 0.0) and robot.latched
    _drive(robot, 3, 0.03)  # a duplicate of an applied command, after RESUME + newer ones
    robot.receive(codec.make_resume(3, 6, 0), 0.04)
    _drive(robot, 6, 0.05)  # not newer than the RESUME
    assert robot.target == (0.0, 0.0) and robot.dropped["stale"] == 1
    _drive(robot, 7, 0.05)
    assert robot.target == (5.0, 5.0)


def test_robot_watchdog_stops_the_motors_after_200_ms_without_command():
    robot = EmulatedRobot(1, step_s=0.005)
    robot.receive(codec.make_resume(1, 0, 0), 0.0)
    _drive(robot, 1, 0.0)
    k = 0
    while k * 0.005 <= codec.WATCHDOG_S:
        robot.receive(codec.make_heartbeat(1, 2 + k, 0), k * 0.005)  # heartbeats do not feed it
        robot.step(k * 0.005)
        assert robot.target == (5.0, 5.0), k
        k += 1
    robot.step(k * 0.005)
    assert robot.target == (0.0, 0.0) and robot.flags & codec.FLAG_WATCHDOG_STOP
    for _ in range(40):  # the wheels spin down through the motor lag (τ = 20 ms)
        robot.step(k * 0.005)
    assert abs(robot.plant.robots["R1"].w_left) < 1e-3
    _drive(robot, 500, 1.0)
    assert robot.target == (5.0, 5.0) and not robot.watchdog_stop  # not latched


def test_robot_rejects_out_of_range_and_other_robots():
    robot = EmulatedRobot(1, geometry=WheelGeometry(0.045, 0.25, 30.0))
    robot.receive(codec.make_resume(1, 0, 0), 0.0)
    _drive(robot, 1, 0.0, 31.0, 0.0)
    assert robot.target == (0.0, 0.0) and robot.flags & codec.FLAG_REJECTED
    robot.receive(codec.make_command(2, 2, 0, 1.0, 1.0), 0.0)
    assert robot.target == (0.0, 0.0) and robot.dropped["robot_id"] == 1
    robot.receive(codec.make_stop(codec.BROADCAST_ID, 3, 0), 0.0)
    assert robot.latched
    status = codec.parse_status(codec.decode_frame(robot.status_frame(0.001)))
    assert status.seq_ack == 3 and status.ack_age_us == 1000 and status.rx_dropped == 2


# -- the C codec, byte for byte ----------------------------------------------------------


@pytest.fixture(scope="module")
def lp_tool(tmp_path_factory) -> Path:
    cc = shutil.which("cc")
    if cc is None:
        pytest.skip("no C compiler (cc) on this machine")
    out = tmp_path_factory.mktemp("lp_tool") / "lp_tool"
    subprocess.run(
        [cc, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", "-O2", "-o", str(out),
         str(C_DIR / "lp_tool.c"), str(C_DIR / "labctl_proto.c")],
        check=True, capture_output=True, text=True,
    )
    return out


def _run(tool: Path, mode: str, text: str) -> str:
    return subprocess.run([str(tool), mode], input=text, capture_output=True, text=True, check=True, timeout=30).stdout


def _random_messages(n: int, seed: int) -> list[tuple[str, bytes]]:
    """(lp_tool encode line, the Python encoding) pairs over every type and edge values."""
    rng = random.Random(seed)
    special = [0.0, -0.0, 1.0, -30.0, 3.4028234663852886e38, 1.401298464324817e-45, 1e-40]
    out = []
    for i in range(n):
        robot_id, seq, t = rng.randrange(256), rng.randrange(65536), rng.randrange(2**32)
        kind = ["command", "heartbeat", "stop", "resume", "status"][i % 5]
        if kind == "command":
            left, right = (rng.choice(special) if rng.random() < 0.3 else rng.uniform(-40, 40) for _ in range(2))
            lb, rb = (struct.unpack("<I", struct.pack("<f", v))[0] for v in (left, right))
            left, right = (struct.unpack("<f", struct.pack("<I", b))[0] for b in (lb, rb))
            line = f"command {robot_id} {seq} {t} {lb:x} {rb:x}"
            out.append((line, codec.make_command(robot_id, seq, t, left, right)))
        elif kind == "status":
            s = Status(rng.randrange(65536), rng.randrange(2**32), rng.randrange(65536), rng.randrange(65536),
                       rng.randrange(-(2**31), 2**31), rng.randrange(-(2**31), 2**31), rng.randrange(65536), rng.randrange(256))
            out.append((f"status {robot_id} {seq} {t} " + " ".join(map(str, s)), codec.make_status(robot_id, seq, t, s)))
        else:
            out.append((f"{kind} {robot_id} {seq} {t}", codec.encode_frame(FrameType[kind.upper()], robot_id, seq, t)))
    return out


def test_c_encoder_matches_python_byte_for_byte(lp_tool):
    messages = _random_messages(500, seed=1)
    lines = _run(lp_tool, "encode", "\n".join(line for line, _ in messages) + "\n").split()
    assert len(lines) == len(messages)
    for (line, expected), got in zip(messages, lines):
        assert bytes.fromhex(got) == expected, line


def _c_decode(tool: Path, stream: bytes) -> tuple[list[codec.Frame], dict[str, int], int]:
    frames, errors, count = [], {}, -1
    for line in _run(tool, "decode", stream.hex()).splitlines():
        parts = line.split()
        if parts[0] == "frame":
            payload = bytes.fromhex(parts[5]) if len(parts) > 5 else b""
            frames.append(codec.Frame(*map(int, parts[1:5]), payload))
        else:
            errors = dict(zip(codec.CAUSES, map(int, parts[1 : 1 + len(codec.CAUSES)])))
            count = int(parts[-1])
    return frames, errors, count


def test_c_and_python_decoders_agree_on_a_faulty_stream(lp_tool):
    rng = random.Random(2)
    pieces = []
    for _, wire in _random_messages(400, seed=3):
        r = rng.random()
        frame = bytearray(wire)
        if r < 0.1:
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
        elif r < 0.15:
            del frame[rng.randrange(len(frame))]
        elif r < 0.2:
            frame = bytearray(rng.randbytes(rng.randrange(1, 90)))
        pieces.append(bytes(frame))
    pieces += list(BAD_INPUTS.values())
    stream = b"".join(pieces)
    decoder = codec.StreamDecoder()
    expected = decoder.feed(stream)
    frames, errors, count = _c_decode(lp_tool, stream)
    assert frames == expected
    assert errors == decoder.errors
    assert count == decoder.frames == len(expected)
    assert all(errors[c] >= 1 for c in codec.CAUSES)


def test_python_decodes_what_c_encodes(lp_tool):
    messages = _random_messages(100, seed=5)
    stream = b"".join(bytes.fromhex(h) for h in _run(lp_tool, "encode", "\n".join(m for m, _ in messages) + "\n").split())
    decoder = codec.StreamDecoder()
    assert decoder.feed(stream) == [codec.decode_frame(wire) for _, wire in messages]
    assert decoder.dropped == 0
