"""Bluetooth serial protocol v2: exact bytes, properties, faults, the robot's acceptance rules
(replays never move it), and the C codec byte for byte and decision for decision."""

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
from labctl.drivers.bluetooth.session import ROBOT_CAUSES, Action, FreshnessClock, RobotSession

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
    frame = codec.make_command(robot_id=1, seq=5, time_us=1000, epoch=0xA1B2C3D4, wheel_left=1.0, wheel_right=-1.0)
    # version 2, type, robot 1, seq u32, time u32, epoch u32, length, payload
    body = (bytes([2, 0x01, 1]) + b"\x05\x00\x00\x00" + b"\xe8\x03\x00\x00" + b"\xd4\xc3\xb2\xa1" + b"\x08"
            + b"\x00\x00\x80\x3f" + b"\x00\x00\x80\xbf")
    assert crc_ccitt_false(body) == 0xD310
    assert codec.pack_frame(FrameType.COMMAND, 1, 5, 1000, 0xA1B2C3D4, body[16:]) == body + b"\x10\xd3"
    assert frame == bytes.fromhex("05020101 05 010103e8 030106d4 c3b2a108 0103803f 010580bf 10d3 00".replace(" ", ""))


@pytest.mark.parametrize(
    "make, type, crc, wire",
    [
        (codec.make_heartbeat, 2, 0xAD6E, "10020207040302010d0c0b0a44332211036ead00"),
        (codec.make_stop, 3, 0x0392, "10020307040302010d0c0b0a4433221103920300"),
    ],
)
def test_empty_frames_exact_bytes(make, type, crc, wire):
    # version 2, type, robot 7, seq 0x01020304, time 0x0A0B0C0D, epoch 0x11223344, length 0
    body = bytes([2, type, 7, 4, 3, 2, 1, 0x0D, 0x0C, 0x0B, 0x0A, 0x44, 0x33, 0x22, 0x11, 0])
    assert crc_ccitt_false(body) == crc
    assert make(7, 0x01020304, 0x0A0B0C0D, 0x11223344) == bytes.fromhex(wire)


def test_resume_frame_carries_the_challenge():
    body = bytes([2, 4, 7, 4, 3, 2, 1, 0x0D, 0x0C, 0x0B, 0x0A, 0x44, 0x33, 0x22, 0x11, 4]) + b"\xef\xbe\xad\xde"
    assert crc_ccitt_false(body) == 0xCAF7
    wire = codec.make_resume(7, 0x01020304, 0x0A0B0C0D, 0x11223344, 0xDEADBEEF)
    assert wire == bytes.fromhex("17020407040302010d0c0b0a4433221104efbeaddef7ca00")
    assert codec.parse_resume(codec.decode_frame(wire)) == 0xDEADBEEF


def test_status_frame_exact_payload():
    status = Status(seq_ack=0x1234BEEF, ack_age_us=1234, rx_count=7, rx_dropped=2, encoder_left=-5, encoder_right=70000,
                    battery_mv=7400, flags=0x03, challenge=0xCAFEF00D)
    frame = codec.decode_frame(codec.make_status(2, 9, 42, 0x55, status))
    assert frame.epoch == 0x55
    assert frame.payload == bytes.fromhex("efbe3412" "d2040000" "0700" "0200" "fbffffff" "70110100" "e81c" "03" "0df0feca")
    assert codec.parse_status(frame) == status


def test_builders_refuse_values_that_do_not_fit():
    with pytest.raises(codec.ProtocolError, match="finite"):
        codec.make_command(1, 0, 0, 1, float("nan"), 0.0)
    with pytest.raises(codec.ProtocolError, match="float32"):
        codec.make_command(1, 0, 0, 1, 1e39, 0.0)
    with pytest.raises(codec.ProtocolError, match="robot_id=256"):
        codec.make_heartbeat(256, 0, 0, 1)
    with pytest.raises(codec.ProtocolError, match="epoch=4294967296"):
        codec.make_stop(1, 0, 0, 2**32)
    with pytest.raises(codec.ProtocolError, match="challenge"):
        codec.make_resume(1, 0, 0, 1, -1)
    with pytest.raises(codec.ProtocolError, match="exceeds"):
        codec.encode_frame(FrameType.STATUS, 1, 0, 0, 1, bytes(33))


# -- bad input: dropped, counted by cause ------------------------------------------------


def _stuff(raw: bytes) -> bytes:
    return codec.cobs_encode(raw) + b"\x00"


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<H", codec.crc16(body))


def _header(version: int, type: int, length: int) -> bytes:
    return bytes([version, type, 1]) + bytes(12) + bytes([length])


GOOD = codec.make_heartbeat(1, 1, 1, 1)
BAD_INPUTS = {
    "cobs": b"garbage\x00",
    "short": _stuff(b"\x01\x02\x03"),
    "crc": _stuff(codec.pack_frame(FrameType.HEARTBEAT, 1, 1, 1, 1)[:-1] + b"\x00"),
    "version": _stuff(_with_crc(_header(1, 2, 0))),  # a protocol v1 frame
    "oversized": _stuff(_with_crc(_header(2, 1, 200) + bytes(8))),
    "length": _stuff(_with_crc(_header(2, 1, 4) + bytes(4))),
    "type": _stuff(_with_crc(_header(2, 0x42, 0))),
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
u32 = st.integers(0, 0xFFFFFFFF)
headers = st.tuples(st.integers(0, 255), u32, u32, u32)
statuses = st.builds(
    Status,
    u32,
    u32,
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(-(2**31), 2**31 - 1),
    st.integers(0, 0xFFFF),
    st.integers(0, 255),
    u32,
)


@st.composite
def wire_frames(draw) -> bytes:
    header = draw(headers)
    kind = draw(st.sampled_from(list(FrameType)))
    if kind == FrameType.COMMAND:
        return codec.make_command(*header, draw(f32), draw(f32))
    if kind == FrameType.STATUS:
        return codec.make_status(*header, draw(statuses))
    if kind == FrameType.RESUME:
        return codec.make_resume(*header, draw(u32))
    return codec.encode_frame(kind, *header)


@given(headers, f32, f32)
def test_command_round_trip(header, left, right):
    frame = codec.decode_frame(codec.make_command(*header, left, right))
    assert (frame.type, frame.robot_id, frame.seq, frame.time_us, frame.epoch) == (FrameType.COMMAND, *header)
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


E = 0x5EC0DE01  # the host's session epoch in these tests


class Host:
    """A minimal host for the pure robot tests: numbered frames of one session, host time [µs]."""

    def __init__(self, robot_id: int, epoch: int = E, seq: int = 100) -> None:
        self.robot_id, self.epoch, self.seq = robot_id, epoch, seq

    def _next(self) -> int:
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return self.seq

    def stop(self, t_us: int) -> bytes:
        return codec.make_stop(self.robot_id, self._next(), t_us, self.epoch)

    def heartbeat(self, t_us: int) -> bytes:
        return codec.make_heartbeat(self.robot_id, self._next(), t_us, self.epoch)

    def resume(self, t_us: int, challenge: int) -> bytes:
        return codec.make_resume(self.robot_id, self._next(), t_us, self.epoch, challenge)

    def command(self, t_us: int, left: float = 5.0, right: float = 5.0) -> bytes:
        return codec.make_command(self.robot_id, self._next(), t_us, self.epoch, left, right)


def _challenge(robot: EmulatedRobot) -> int:
    return robot.session.challenge


def _started(robot_id: int = 1, step_s: float = 0.005) -> tuple[EmulatedRobot, Host]:
    """A robot in a session with the test host, resumed, at robot time 0 (host time 1 s ahead)."""
    robot = EmulatedRobot(robot_id, step_s=step_s, random_u32=iter(range(1000, 100000)).__next__)
    host = Host(robot_id)
    robot.receive(host.stop(1_000_000), 0.0)
    robot.receive(host.resume(1_000_000, _challenge(robot)), 0.0)
    return robot, host


def test_corrupted_commands_never_move_the_robot():
    robot, host = _started(1)
    rng = random.Random(4)
    for k in range(1, 300):
        frame = bytearray(host.command(1_000_000 + k * 5000, 10.0, 10.0))
        i = rng.randrange(len(frame) - 1)
        fault = rng.choice(["flip", "drop", "duplicate"])
        if fault == "flip":
            frame[i] ^= 1 << rng.randrange(8)
        elif fault == "drop":
            del frame[i]
        else:
            frame.insert(i, frame[i])
        robot.receive(bytes(frame) + b"\x00", k * 0.005)
        robot.step(k * 0.005)
    assert robot.commands_applied == 0
    assert robot.pose() == Pose(0.0, 0.0, 0.0)
    assert robot.decoder.dropped >= 299


# -- robot behaviour (pure, in robot time) -----------------------------------------------


def test_robot_boots_latched_without_a_session_and_stop_latches_until_a_fresh_resume():
    robot = EmulatedRobot(3, random_u32=iter(range(7, 1000)).__next__)
    host = Host(3)
    robot.receive(host.command(0), 0.0)
    assert robot.target == (0.0, 0.0) and robot.latched and robot.dropped["epoch"] == 1  # no session yet
    (status_frame,) = robot.receive(host.stop(0), 0.0)  # a STOP opens the session, answered at once
    status = codec.decode_frame(status_frame)
    assert status.epoch == E and codec.parse_status(status).challenge == _challenge(robot)
    robot.receive(host.command(0), 0.0)
    assert robot.target == (0.0, 0.0) and robot.dropped["latched"] == 1
    robot.receive(host.resume(0, _challenge(robot) ^ 1), 0.0)
    assert robot.latched and robot.dropped["challenge"] == 1
    challenge = _challenge(robot)
    robot.receive(host.resume(0, challenge), 0.0)
    assert not robot.latched and _challenge(robot) != challenge  # a challenge is good once
    robot.receive(host.command(0), 0.0)
    assert robot.target == (5.0, 5.0)
    robot.receive(host.stop(10_000), 0.01)
    robot.receive(host.command(20_000), 0.02)
    assert robot.target == (0.0, 0.0) and robot.latched


def test_robot_watchdog_stops_the_motors_after_200_ms_without_command():
    robot, host = _started(1)
    robot.receive(host.command(1_000_000), 0.0)
    k = 0
    while k * 0.005 <= codec.WATCHDOG_S:
        robot.receive(host.heartbeat(1_000_000 + k * 5000), k * 0.005)  # heartbeats do not feed it
        robot.step(k * 0.005)
        assert robot.target == (5.0, 5.0), k
        k += 1
    robot.step(k * 0.005)
    assert robot.target == (0.0, 0.0) and robot.flags & codec.FLAG_WATCHDOG_STOP
    for _ in range(40):  # the wheels spin down through the motor lag (τ = 20 ms)
        robot.step(k * 0.005)
    assert abs(robot.plant.robots["R1"].w_left) < 1e-3
    robot.receive(host.command(2_000_000), 1.0)
    assert robot.target == (5.0, 5.0) and not robot.watchdog_stop  # not latched


def test_robot_rejects_out_of_range_and_other_robots():
    robot, host = _started(1)
    robot.receive(host.command(1_000_000, 31.0, 0.0), 0.0)
    assert robot.target == (0.0, 0.0) and robot.flags & codec.FLAG_REJECTED
    robot.receive(codec.make_command(2, host._next(), 1_000_000, E, 1.0, 1.0), 0.0)
    assert robot.target == (0.0, 0.0) and robot.dropped["robot_id"] == 1
    robot.receive(codec.make_stop(codec.BROADCAST_ID, 0, 0, 0), 0.0)
    assert robot.latched and robot.session.epoch == E  # a broadcast STOP latches, never opens a session
    status = codec.parse_status(codec.decode_frame(robot.status_frame(0.001)))
    assert status.seq_ack == host.seq - 1 and status.ack_age_us == 1000 and status.rx_dropped == 2


# -- replays never move the robot (pure: the rules of session.py) ------------------------


def test_replayed_commands_alone_are_stale_and_late():
    robot, host = _started(1)
    capture = [host.command(1_000_000 + k * 5000) for k in range(50)]
    for k, frame in enumerate(capture):
        robot.receive(frame, k * 0.005)
    applied = robot.commands_applied
    robot.receive(b"".join(capture), 2.0)  # 2 s later, the same bytes again
    assert robot.commands_applied == applied == 50
    assert robot.dropped["stale"] == 50


def test_replayed_resume_command_pair_after_the_host_went_silent_never_moves_the_robot():
    robot, host = _started(1)
    robot.receive(host.stop(1_000_000), 0.0)
    pair = host.resume(1_000_000, _challenge(robot)) + host.command(1_000_000)  # as the host writes them
    robot.receive(pair, 0.0)
    assert robot.target == (5.0, 5.0)
    robot.receive(host.stop(1_005_000), 0.005)
    # the host is silent for 1 s; the robot is latched; the pair is replayed: refused
    robot.receive(pair, 1.0)
    assert robot.latched and robot.target == (0.0, 0.0)
    assert robot.dropped["stale"] == 2
    # and with the window out of the way (a fresh STOP of another session), still no
    other = Host(1, epoch=E + 1, seq=0)
    robot.receive(other.stop(5_000_000), 1.1)
    robot.receive(pair, 1.2)
    assert robot.latched and robot.dropped["epoch"] == 2
    assert robot.commands_applied == 1


def test_a_resume_is_good_once_even_in_order():
    robot = EmulatedRobot(1, random_u32=iter(range(50, 1000)).__next__)
    host = Host(1)
    robot.receive(host.stop(0), 0.0)
    resume = host.resume(0, _challenge(robot))
    robot.receive(resume, 0.0)
    robot.receive(host.stop(1000), 0.001)
    # a frame whose sequence is newer but whose challenge was spent (a forged-order replay)
    spent = codec.make_resume(1, host._next(), 2000, E, codec.parse_resume(codec.decode_frame(resume)))
    robot.receive(spent + host.command(2000), 0.002)
    assert robot.latched and robot.dropped["challenge"] == 1 and robot.dropped["latched"] == 1


def test_commands_held_back_longer_than_the_watchdog_are_late():
    robot, host = _started(1)
    for k in range(20):  # a healthy link: the clock learns the path's delay
        robot.receive(host.command(1_000_000 + k * 5000), k * 0.005 + 0.002)
    held = [host.command(1_100_000 + k * 5000) for k in range(100)]  # 0.5 s of commands stuck in a buffer
    robot.receive(b"".join(held), 0.100 + 0.5 + 0.002)  # all arrive at once, the newest just sent
    late = robot.dropped["late"]
    assert 55 <= late <= 62  # those older than 200 ms: about 60 of them
    assert robot.commands_applied == 20 + 100 - late


def test_freshness_clock_tolerates_a_fast_robot_clock_but_not_a_delay():
    clock = FreshnessClock()
    host_us, worst = 0, 0
    for k in range(200_000):  # 1000 s at 200 Hz, robot clock 500 ppm fast, 1 ms of jitter
        host_us = k * 5000
        rx = round(host_us * 1.0005) + (k * 7919) % 1000
        worst = max(worst, clock.observe(host_us & 0xFFFFFFFF, rx & 0xFFFFFFFF))
    assert worst < 5000
    assert clock.observe(host_us & 0xFFFFFFFF, (round(host_us * 1.0005) + 300_000) & 0xFFFFFFFF) > 200_000


def test_reboot_and_host_restart_need_a_new_session_and_challenge():
    robot, host = _started(1)
    robot.receive(host.command(1_000_000), 0.0)
    old = host.command(1_005_000)
    rebooted = EmulatedRobot(1, random_u32=iter(range(9000, 99999)).__next__)
    rebooted.receive(old, 0.01)
    assert rebooted.commands_applied == 0 and rebooted.dropped["epoch"] == 1
    restarted = Host(1, epoch=E ^ 0xFFFF, seq=0)  # a restarted host: new epoch, sequence from 0
    robot.receive(restarted.stop(0), 0.02)
    robot.receive(restarted.resume(0, _challenge(robot)) + restarted.command(0, 1.0, 1.0), 0.02)
    assert robot.target == (1.0, 1.0)  # heard despite its lower sequence numbers
    robot.receive(old, 0.03)  # the previous host's frame
    assert robot.target == (1.0, 1.0) and robot.dropped["epoch"] == 1


def test_sequence_wraps_within_a_session():
    robot = EmulatedRobot(1, random_u32=iter(range(1, 99)).__next__)
    host = Host(1, seq=0xFFFFFFF0)
    robot.receive(host.stop(0), 0.0)
    robot.receive(host.resume(0, _challenge(robot)), 0.0)
    for k in range(40):
        robot.receive(host.command(k * 5000), k * 0.005)
    assert host.seq < 0x100 and robot.commands_applied == 40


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
        robot_id, seq, t, epoch = rng.randrange(256), rng.randrange(2**32), rng.randrange(2**32), rng.randrange(2**32)
        head = f"{robot_id} {seq} {t} {epoch}"
        kind = ["command", "heartbeat", "stop", "resume", "status"][i % 5]
        if kind == "command":
            left, right = (rng.choice(special) if rng.random() < 0.3 else rng.uniform(-40, 40) for _ in range(2))
            lb, rb = (struct.unpack("<I", struct.pack("<f", v))[0] for v in (left, right))
            left, right = (struct.unpack("<f", struct.pack("<I", b))[0] for b in (lb, rb))
            out.append((f"command {head} {lb:x} {rb:x}", codec.make_command(robot_id, seq, t, epoch, left, right)))
        elif kind == "status":
            s = Status(rng.randrange(2**32), rng.randrange(2**32), rng.randrange(65536), rng.randrange(65536),
                       rng.randrange(-(2**31), 2**31), rng.randrange(-(2**31), 2**31), rng.randrange(65536), rng.randrange(256),
                       rng.randrange(2**32))
            out.append((f"status {head} " + " ".join(map(str, s)), codec.make_status(robot_id, seq, t, epoch, s)))
        elif kind == "resume":
            challenge = rng.randrange(2**32)
            out.append((f"resume {head} {challenge}", codec.make_resume(robot_id, seq, t, epoch, challenge)))
        else:
            out.append((f"{kind} {head}", codec.encode_frame(FrameType[kind.upper()], robot_id, seq, t, epoch)))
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
            payload = bytes.fromhex(parts[6]) if len(parts) > 6 else b""
            frames.append(codec.Frame(*map(int, parts[1:6]), payload))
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


# -- the robot rules, decision for decision ----------------------------------------------


def _robot_script(seed: int, n: int) -> list[tuple[bytes, int, int]]:
    """(wire frame, robot receive time [µs], random u32) for a robot (id 1) hearing two hosts'
    sessions with everything a bad link or an attacker adds: replays of captured frames (alone,
    in RESUME+COMMAND pairs, after a RESUME, across sessions), late frames, out-of-range and
    non-finite speeds, other robots, broadcast STOPs, clock wrap."""
    rng = random.Random(seed)
    rx = 2**32 - 3_000_000  # the robot's clock wraps during the script
    offset = rng.randrange(2**32)  # host clock = robot clock + offset
    challenge = None
    hosts = [Host(1, epoch=rng.randrange(1, 2**32), seq=rng.randrange(2**32)) for _ in range(2)]
    host = hosts[0]
    captured: list[bytes] = []
    out = []

    def emit(frame: bytes, delay_us: int = 0) -> None:
        out.append((frame, (rx + delay_us) & 0xFFFFFFFF, rng.randrange(2**32)))
        captured.append(frame)

    for _ in range(n):
        rx += rng.randrange(100, 20_000)
        t = (rx - offset) & 0xFFFFFFFF
        r = rng.random()
        if r < 0.05:
            emit(host.stop(t))
        elif r < 0.12:
            emit(host.resume(t, challenge if challenge is not None and rng.random() < 0.8 else rng.randrange(2**32)))
        elif r < 0.55:
            speed = rng.choice([1.0, -29.9, 30.5, float("inf"), float("nan"), 12.25])
            frame = codec.encode_frame(FrameType.COMMAND, 1, host._next(), t, host.epoch, codec.COMMAND_PAYLOAD.pack(speed, 1.0))
            emit(frame, rng.choice([0, 0, 0, 150_000, 250_000, 3_000_000]))
        elif r < 0.65:
            emit(host.heartbeat(t))
        elif r < 0.80 and captured:
            for frame in rng.sample(captured, min(len(captured), rng.randrange(1, 3))):
                out.append((frame, rx & 0xFFFFFFFF, rng.randrange(2**32)))
        elif r < 0.85:
            host = hosts[1] if host is hosts[0] else hosts[0]
        elif r < 0.90:
            emit(codec.make_stop(codec.BROADCAST_ID, 0, t, 0))
        elif r < 0.95:
            emit(codec.make_command(2, host._next(), t, host.epoch, 1.0, 1.0))
        else:
            emit(codec.make_status(1, 0, t, host.epoch, Status(0, 0, 0, 0, 0, 0, 0)))
        challenge = None if rng.random() < 0.1 else out[-1][2]  # sometimes the host knows the new challenge
    return out


def _python_rules(script, limit: float, first_challenge: int) -> tuple[list[str], dict[str, int]]:
    session = RobotSession(1, limit, first_challenge)
    decoder = codec.StreamDecoder()
    lines = []
    for wire, rx, rnd in script:
        for frame in decoder.feed(wire):
            d = session.handle(frame, rx, rnd)
            cause = ROBOT_CAUSES.index(d.cause) if d.cause else -1
            lines.append(f"{int(d.action)} {cause} {int(d.answer)} {session.epoch} {session.challenge} "
                         f"{int(session.latched)} {session.window} {session.seq_ack} {session.rx_count}")
    return lines, session.dropped


def test_c_and_python_robot_rules_agree_on_a_hostile_script(lp_tool):
    limit = struct.unpack("<f", struct.pack("<f", 30.0 * 1.001))[0]
    limit_bits = struct.unpack("<I", struct.pack("<f", limit))[0]
    actions: set[int] = set()
    causes: set[str] = set()
    for seed in range(4):
        script = _robot_script(seed, 3000)
        text = f"init 1 {limit_bits:x} 77\n" + "".join(f"{w.hex()} {rx} {rnd}\n" for w, rx, rnd in script)
        c_lines = _run(lp_tool, "session", text).splitlines()
        py_lines, dropped = _python_rules(script, limit, 77)
        assert c_lines[:-1] == py_lines
        assert c_lines[-1] == "dropped " + " ".join(str(dropped[c]) for c in ROBOT_CAUSES)
        actions |= {int(line.split()[0]) for line in py_lines}
        causes |= {c for c, n in dropped.items() if n}
    assert actions == {int(a) for a in Action}  # every action happened
    assert causes == set(ROBOT_CAUSES)  # and every cause


def test_replays_in_the_hostile_script_never_drive_the_robot():
    limit = 30.0 * 1.001
    script = _robot_script(11, 3000)
    session = RobotSession(1, limit, 77)
    decoder = codec.StreamDecoder()
    seen: set[bytes] = set()
    replays = 0
    for wire, rx, rnd in script:
        replay = wire in seen
        seen.add(wire)
        for frame in decoder.feed(wire):
            d = session.handle(frame, rx, rnd)
            if replay:
                replays += 1
                assert d.action not in (Action.DRIVE, Action.RESUME), frame
    assert replays > 300
