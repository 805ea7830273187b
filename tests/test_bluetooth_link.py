"""The Bluetooth link over a real socat pty pair, against the robot emulator process.

No timed assertions on speed: waits are bounded loops with deadlines; the watchdog's timing
is checked in the emulator's own robot time.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import pytest

from labctl.core.control import WheelGeometry
from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.codec import FrameType
from labctl.drivers.bluetooth.link import BluetoothLink, BluetoothLinkOptions
from labctl.errors import ProfileError
from labctl.runtime.ports import DriverError, RobotCommand, RobotLink
from labctl.runtime.registry import ROBOT_LINKS, validate_options

SOCAT = shutil.which("socat")
needs_socat = pytest.mark.skipif(SOCAT is None, reason="socat is not installed (Debian package socat)")
GEOMETRY = WheelGeometry(0.045, 0.25, 30.0)
H = 0.005


def wait_for(predicate: Callable[[], object], timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


async def await_for(predicate: Callable[[], object], timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        await asyncio.sleep(0.01)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def health_if(link: BluetoothLink, up: bool):
    """The link's health if its ``up`` is as asked, else None (for waits)."""
    health = link.health()
    return health if health.up == up else None


class PtyPair:
    """``socat`` joining two ptys, reachable at stable symlinks ``host`` and ``robot``."""

    def __init__(self, directory: Path) -> None:
        self.host = directory / "host"
        self.robot = directory / "robot"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(
            [SOCAT, "-d", "-d", f"pty,raw,echo=0,link={self.host}", f"pty,raw,echo=0,link={self.robot}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_for(lambda: self.host.exists() and self.robot.exists(), 10, "socat's pty links")

    def kill(self) -> None:
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
            self.proc = None
        for path in (self.host, self.robot):  # socat removes them on a clean exit, not on SIGKILL
            if path.is_symlink():
                path.unlink()


class EmulatorProcess:
    """``python -m labctl.drivers.bluetooth.emulator`` with its JSON lines collected."""

    def __init__(self, port: Path, robot_id: int, *extra: str) -> None:
        self.lines: list[dict] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "labctl.drivers.bluetooth.emulator", "--port", str(port),
             "--robot-id", str(robot_id), "--print-hz", "50", *extra],
            stdout=subprocess.PIPE,
            text=True,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(json.loads(line))

    def events(self, name: str) -> list[dict]:
        return [line for line in list(self.lines) if line.get("event") == name]

    def latest(self) -> dict | None:
        reports = [line for line in list(self.lines) if "event" not in line]
        return reports[-1] if reports else None

    def wait_open(self, count: int = 1) -> None:
        wait_for(lambda: len(self.events("open")) >= count, 20, f"the emulator to open its port ({count})")

    def stop(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(5)
        final = self.events("final")
        return final[-1] if final else {}


@pytest.fixture
def pair(tmp_path):
    if SOCAT is None:
        pytest.skip("socat is not installed (Debian package socat)")
    ptys = PtyPair(tmp_path)
    ptys.start()
    try:
        yield ptys
    finally:
        ptys.kill()


@pytest.fixture
def emulators():
    started: list[EmulatorProcess] = []

    def start(port: Path, robot_id: int = 1, *extra: str) -> EmulatorProcess:
        emu = EmulatorProcess(port, robot_id, *extra)
        started.append(emu)
        emu.wait_open()
        return emu

    try:
        yield start
    finally:
        for emu in started:
            if emu.proc.poll() is None:
                emu.proc.send_signal(signal.SIGCONT)  # a test may have stopped it
            emu.stop()


def command(k: int, v: float, omega: float) -> RobotCommand:
    right, left = GEOMETRY.to_wheels(v, omega)
    return RobotCommand(k, k * H, v, omega, right, left)


async def drive(link: BluetoothLink, ticks: int, v: float, omega: float, k0: int = 0) -> None:
    for k in range(k0, k0 + ticks):
        link.send(command(k, v, omega))
        await asyncio.sleep(H)


# -- options and open errors -------------------------------------------------------------


def test_options_are_validated_with_the_field_named():
    plugin, options = validate_options(ROBOT_LINKS, "drivers.links[0]", {"driver": "bluetooth", "port": "/dev/rfcomm0", "robot_id": 3})
    assert options.baud == 115200 and options.status_timeout_s == 0.5
    assert isinstance(plugin.create(options, None, "R1"), RobotLink)
    with pytest.raises(ProfileError, match=r"drivers.links\[0\].robot_id = 300"):
        validate_options(ROBOT_LINKS, "drivers.links[0]", {"driver": "bluetooth", "port": "/dev/rfcomm0", "robot_id": 300})
    with pytest.raises(ProfileError, match=r"drivers.links\[0\].parity"):
        validate_options(ROBOT_LINKS, "drivers.links[0]", {"driver": "bluetooth", "port": "/dev/x", "robot_id": 1, "parity": "N"})


def test_package_import_does_not_import_pyserial():
    code = "import sys, labctl.drivers.bluetooth; print('serial' in sys.modules, 'zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60).stdout
    assert out.split() == ["False", "False"]


def test_open_names_a_missing_port(tmp_path):
    link = BluetoothLink("R1", BluetoothLinkOptions(port=str(tmp_path / "rfcomm9"), robot_id=1))
    with pytest.raises(DriverError, match=r"R1: port .*rfcomm9 does not exist"):
        asyncio.run(link.open())


def test_open_names_a_port_that_cannot_be_opened(tmp_path):
    not_a_tty = tmp_path / "plain-file"
    not_a_tty.write_text("")
    link = BluetoothLink("R1", BluetoothLinkOptions(port=str(not_a_tty), robot_id=1))
    with pytest.raises(DriverError, match=r"R1: cannot open .*plain-file"):
        asyncio.run(link.open())


@needs_socat
def test_a_port_held_by_another_link_is_refused(pair):
    async def scenario():
        first = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=1))
        await first.open()
        try:
            second = BluetoothLink("R2", BluetoothLinkOptions(port=str(pair.host), robot_id=2))
            with pytest.raises(DriverError, match=r"R2: cannot open .*host"):
                await second.open()
        finally:
            await first.close()

    asyncio.run(scenario())


# -- against the emulator ----------------------------------------------------------------


@needs_socat
def test_commands_reach_the_emulator_and_move_it(pair, emulators):
    emu = emulators(pair.robot, 1)

    async def scenario():
        link = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=1))
        await link.open()
        try:
            await await_for(lambda: link.health().up, 10, "the link to come up")
            assert emu.latest() is None or emu.latest()["latched"]  # boots latched
            await drive(link, 200, 0.2, 0.5)
            moving = link.health()
            link.stop(command(200, 0.0, 0.0)._replace(stop=True))
            await await_for(lambda: (emu.latest() or {}).get("latched"), 10, "the STOP to latch")
            await await_for(lambda: link.health().extra["robot_flags"] == codec.FLAG_LATCHED_STOP, 10, "STATUS to show the latch")
            return moving, link.health()
        finally:
            await link.close()

    moving, stopped = asyncio.run(scenario())
    final = emu.stop()
    assert moving.up and stopped.up
    assert moving.round_trip_s is not None and 0.0 < moving.round_trip_s < 1.0
    assert stopped.sent >= 202 and stopped.lost == 0
    assert final["commands_applied"] == 200
    assert sum(final["dropped"].values()) == 0
    assert final["x"] > 0.05 and final["theta"] > 0.1  # drove forward and turned left
    assert stopped.extra["encoder_left"] > 0 and stopped.extra["encoder_right"] > stopped.extra["encoder_left"]


@needs_socat
def test_emulator_that_stops_hearing_commands_stops_itself_within_the_watchdog(pair, emulators):
    emu = emulators(pair.robot, 1)

    async def scenario():
        link = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=1))
        await link.open()
        try:
            await await_for(lambda: link.health().up, 10, "the link to come up")
            await drive(link, 60, 0.3, 0.0)
            # no more commands; the link keeps sending heartbeats, which do not feed the watchdog
            await await_for(lambda: (emu.latest() or {}).get("watchdog_stop"), 10, "the watchdog stop")
            await await_for(
                lambda: int(link.health().extra["robot_flags"]) & codec.FLAG_WATCHDOG_STOP, 10, "STATUS to show it"
            )
            assert link.health().up  # the link itself is fine
            x0 = emu.latest()["x"]
            await asyncio.sleep(0.3)
            return x0
        finally:
            await link.close()

    x_after_trip = asyncio.run(scenario())
    final = emu.stop()
    assert final["watchdog_trips"] == 1
    assert codec.WATCHDOG_S < final["watchdog_delay_s"] <= codec.WATCHDOG_S + H + 1e-6
    assert abs(final["wheel_left"]) < 1e-3 and abs(final["wheel_right"]) < 1e-3
    assert abs(final["x"] - x_after_trip) < 0.01  # only the spin-down after the trip


@needs_socat
def test_unplugging_marks_the_link_down_and_it_reconnects(pair, emulators):
    emu = emulators(pair.robot, 1)

    async def scenario():
        link = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=1, reconnect_min_s=0.05, reconnect_max_s=0.2))
        await link.open()
        try:
            await await_for(lambda: link.health().up, 10, "the link to come up")
            await drive(link, 40, 0.2, 0.0)
            pair.kill()  # the pty disappears, as /dev/rfcomm0 does when the robot goes away
            down = await await_for(lambda: health_if(link, up=False), 10, "the link to go down")
            await drive(link, 10, 0.2, 0.0, k0=40)  # never raises while down
            dropped = link.health().extra["dropped_down"]
            # unplugged, the emulator hears nothing and stops itself
            await await_for(lambda: emu.latest()["watchdog_stop"], 10, "the emulator's watchdog stop")
            pair.start()  # same paths, new ptys
            emu.wait_open(2)
            await await_for(lambda: link.health().up, 20, "the link to come back")
            applied = emu.latest()["commands_applied"]
            await drive(link, 40, 0.2, 0.0, k0=50)
            await await_for(lambda: emu.latest()["commands_applied"] >= applied + 40, 10, "commands after the reconnect")
            return down, dropped, link.health()
        finally:
            await link.close()

    down, dropped, after = asyncio.run(scenario())
    final = emu.stop()
    assert str(pair.host) in down.detail and ("lost" in down.detail or "gone" in down.detail)
    assert dropped >= 10
    assert after.up and after.extra["reconnects"] == 1
    assert final["watchdog_trips"] >= 1  # the emulator stopped itself while unplugged
    assert final["commands_applied"] == 80


@needs_socat
def test_bad_frames_reaching_the_robot_are_dropped_counted_and_never_move_it(pair, emulators):
    import serial

    emu = emulators(pair.robot, 1)
    epoch = 0x0BADF00D

    def header(version: int, type: int, length: int) -> bytes:
        return bytes([version, type, 1, 9, 0, 0, 0]) + bytes(4) + epoch.to_bytes(4, "little") + bytes([length])

    bad = [
        b"garbage\x00",  # cobs
        b"\x01" * 300 + b"\x00",  # overrun
        codec.cobs_encode(b"\x01\x02") + b"\x00",  # short
        _stuffed_with_crc(header(1, FrameType.COMMAND, 8) + bytes(8)),  # version (a v1 robot's host)
        _stuffed_with_crc(header(2, FrameType.COMMAND, 250) + bytes(8)),  # oversized
        _stuffed_with_crc(header(2, FrameType.COMMAND, 4) + bytes(4)),  # length
        _stuffed_with_crc(header(2, 0x55, 0)),  # type
        _flip(codec.make_command(1, 10, 0, epoch, 5.0, 5.0), 12),  # crc
        codec.make_command(2, 11, 0, epoch, 5.0, 5.0),  # robot_id
    ]
    with serial.Serial(str(pair.host), 115200, timeout=0.05) as port:
        port.write(b"\x00" + codec.make_stop(1, 1, 0, epoch) + b"".join(bad) + codec.make_heartbeat(1, 12, 0, epoch))
        decoder = codec.StreamDecoder()
        deadline = time.monotonic() + 10
        status = None
        while time.monotonic() < deadline and (status is None or status.seq_ack != 12):
            for frame in decoder.feed(port.read(256)):
                status = codec.parse_status(frame)
        assert status is not None and status.seq_ack == 12
    final = emu.stop()
    assert status.rx_dropped == len(bad) and status.rx_count == 2
    assert {k: v for k, v in final["dropped"].items() if v} == {
        "cobs": 1, "overrun": 1, "short": 1, "version": 1, "oversized": 1, "length": 1, "type": 1, "crc": 1, "robot_id": 1,
    }
    assert final["commands_applied"] == 0 and final["x"] == 0.0 and final["y"] == 0.0


@needs_socat
def test_link_counts_bad_frames_from_the_robot(pair):
    """The test plays the robot on the raw pty: garbage, another robot's STATUS, then a good one."""
    fd = os.open(pair.robot, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)

    async def scenario():
        link = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=4))
        await link.open()
        try:
            decoder = codec.StreamDecoder()
            received = await await_for(lambda: decoder.feed(_read_all(fd)), 10, "the link's first frame")
            stop = received[0]
            assert stop.type == FrameType.STOP and stop.robot_id == 4 and stop.epoch == link.epoch != 0
            status = codec.Status(stop.seq, 500, 1, 0, 10, 20, 7400, codec.FLAG_LATCHED_STOP, 1234)
            os.write(fd, b"noise\x00" + _flip(codec.make_status(4, 0, 0, stop.epoch, status), 5)
                     + codec.make_status(5, 0, 0, stop.epoch, status)
                     + codec.make_status(4, 0, 0, stop.epoch ^ 1, status))  # another session's
            await asyncio.sleep(0.05)
            assert not link.health().up
            newest = decoder.feed(_read_all(fd))[-1]  # a robot acknowledges what it has read
            os.write(fd, codec.make_status(4, 1, 0, stop.epoch, status._replace(seq_ack=newest.seq, ack_age_us=0)))
            return await await_for(lambda: health_if(link, up=True), 10, "the link to come up")
        finally:
            await link.close()

    try:
        health = asyncio.run(scenario())
    finally:
        os.close(fd)
    assert health.extra["rx_cobs"] == 1 and health.extra["rx_crc"] == 1 and health.extra["wrong_robot"] == 1
    assert health.extra["foreign_session"] == 1
    assert health.extra["encoder_right"] == 20 and health.extra["battery_v"] == 7.4
    assert "latched stop" in health.detail
    assert health.round_trip_s is not None and health.round_trip_s >= 0.0


@needs_socat
def test_emulator_publishes_its_pose_on_zenoh(pair, emulators):
    zenoh = pytest.importorskip("zenoh")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    emu = emulators(pair.robot, 1, "--zenoh-pose-key", "labctl/lab/pose/R1", "--zenoh-listen", endpoint)
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    samples: list[dict] = []
    session = zenoh.open(config)
    try:
        subscriber = session.declare_subscriber("labctl/lab/pose/*", lambda s: samples.append(json.loads(s.payload.to_bytes())))

        async def scenario():
            link = BluetoothLink("R1", BluetoothLinkOptions(port=str(pair.host), robot_id=1))
            await link.open()
            try:
                await await_for(lambda: link.health().up and samples, 20, "link up and a pose sample")
                await drive(link, 100, 0.3, 0.0)
                await await_for(lambda: samples[-1]["x"] > 0.02, 10, "the published pose to move")
            finally:
                await link.close()

        asyncio.run(scenario())
        subscriber.undeclare()
    finally:
        session.close()
    emu.stop()
    assert set(samples[-1]) == {"frame", "capture_time", "x", "y", "theta"}
    frames = [s["frame"] for s in samples]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)


def _stuffed_with_crc(body: bytes) -> bytes:
    return codec.cobs_encode(body + codec.CRC.pack(codec.crc16(body))) + b"\x00"


def _flip(frame: bytes, index: int) -> bytes:
    """The frame with one bit flipped in byte ``index`` of its unstuffed form (a CRC error)."""
    raw = bytearray(codec.cobs_decode(frame[:-1]))
    raw[index] ^= 0x10
    return codec.cobs_encode(bytes(raw)) + b"\x00"


def _read_all(fd: int) -> bytes:
    try:
        return os.read(fd, 4096)
    except BlockingIOError:
        return b""
