"""A robot emulator that speaks the Bluetooth serial protocol (``PROTOCOL.md``) on a serial port.

Run it on one end of a pty pair (``socat -d -d pty,raw,echo=0,link=A pty,raw,echo=0,link=B``)
and point a :class:`BluetoothLink` at the other::

    python -m labctl.drivers.bluetooth.emulator --port B --robot-id 1 --name R1 \\
        [--x 0 --y 0 --theta 0] [--print-hz 10] [--receipt-log FILE] [--deaf-after-s S] \\
        [--zenoh-pose-key labctl/lab/pose/R1 --zenoh-listen tcp/127.0.0.1:7447]

:class:`EmulatedRobot` is the firmware's behaviour without I/O (the acceptance rules of
:class:`~labctl.drivers.bluetooth.session.RobotSession`, the watchdog, STATUS), integrating its
motion with :class:`labctl.sim.plant.Plant` at a fixed step; :func:`run` is the I/O loop
around it. The emulator reopens its port when it
disappears (the robot keeps its pose; the watchdog stops it meanwhile). It prints JSON
lines on stdout: ``{"event": ...}`` on open/loss, the pose at ``--print-hz``, and a final
summary on SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import selectors
import signal
import sys
import time
from typing import Any, Callable, TextIO

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose
from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.session import Action, RobotSession
from labctl.sim.plant import Plant, PlantConfig


def clock_us(now: float) -> int:
    return int(now * 1e6) & 0xFFFFFFFF


class EmulatedRobot:
    """The robot side of the protocol, on a plant with one robot. Times are seconds on the
    robot's monotonic clock; ``receive`` handles bytes, ``step`` integrates one fixed step h."""

    def __init__(
        self,
        robot_id: int,
        name: str = "R1",
        pose: Pose = Pose(0.0, 0.0, 0.0),
        geometry: WheelGeometry = WheelGeometry(0.045, 0.25, 30.0),
        step_s: float = 0.005,
        counts_per_rev: int = 2048,
        battery_mv: int = 7400,
        on_command: Callable[[codec.Frame, float], None] | None = None,
        random_u32: Callable[[], int] = lambda: secrets.randbits(32),
    ) -> None:
        self.robot_id = robot_id
        self.name = name
        self.geometry = geometry
        self.h = step_s
        self.counts_per_rev = counts_per_rev
        self.battery_mv = battery_mv
        self.on_command = on_command
        self.plant = Plant(
            PlantConfig(h=step_s, substeps=1, position_noise_m=0.0, heading_noise_rad=0.0),
            {name: (pose, geometry)},
        )
        self.decoder = codec.StreamDecoder()
        self.random_u32 = random_u32
        # boots latched with no session: nothing moves before a STOP and a fresh RESUME
        self.session = RobotSession(robot_id, geometry.wheel_speed_max * 1.001, random_u32())
        self.watchdog_stop = False
        self.rejected = False
        self.target = (0.0, 0.0)  # (left, right) [rad/s]
        self.last_command_at: float | None = None
        self.ack_at: float | None = None
        self.commands_applied = 0
        self.watchdog_trips = 0
        self.watchdog_delay_s: float | None = None  # last trip: step time − last accepted COMMAND [s]
        self._seq = 0
        self._angle = [0.0, 0.0]  # wheel angles [rad] left, right

    # -- receive -------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> list[bytes]:
        """Handle received bytes; returns frames to send at once (STATUS for a HEARTBEAT)."""
        replies = []
        for frame in self.decoder.feed(data):
            reply = self._handle(frame, now)
            if reply:
                replies.append(reply)
        return replies

    def _handle(self, frame: codec.Frame, now: float) -> bytes | None:
        session = self.session
        acked = session.rx_count
        decision = session.handle(frame, clock_us(now), self.random_u32())
        if session.rx_count != acked:
            self.ack_at = now
        action = decision.action
        if action == Action.STOP:
            self.target = (0.0, 0.0)
        elif action == Action.REJECT:
            self.rejected = True
            self.target = (0.0, 0.0)
        elif action == Action.DRIVE:
            self.target = session.target
            self.last_command_at = now
            self.watchdog_stop = False
            self.commands_applied += 1
            if self.on_command is not None:
                self.on_command(frame, now)
        return self.status_frame(now) if decision.answer else None

    @property
    def latched(self) -> bool:
        return self.session.latched

    @property
    def dropped(self) -> dict[str, int]:
        return self.session.dropped

    # -- time --------------------------------------------------------------------------
    def step(self, now: float) -> None:
        """Enforce the watchdog at ``now`` and integrate one step h."""
        if self.target != (0.0, 0.0) and (self.last_command_at is None or now - self.last_command_at > codec.WATCHDOG_S):
            self.target = (0.0, 0.0)
            self.watchdog_stop = True
            self.watchdog_trips += 1
            if self.last_command_at is not None:
                self.watchdog_delay_s = now - self.last_command_at
        left, right = (0.0, 0.0) if self.latched else self.target
        self.plant.apply({self.name: self.geometry.from_wheels(right, left)})
        self.plant.advance()
        robot = self.plant.robots[self.name]
        self._angle[0] += robot.w_left * self.h
        self._angle[1] += robot.w_right * self.h

    def encoders(self) -> tuple[int, int]:
        k = self.counts_per_rev / (2.0 * math.pi)
        return tuple(_wrap_i32(round(a * k)) for a in self._angle)  # type: ignore[return-value]

    @property
    def flags(self) -> int:
        return (
            (codec.FLAG_LATCHED_STOP if self.latched else 0)
            | (codec.FLAG_WATCHDOG_STOP if self.watchdog_stop else 0)
            | (codec.FLAG_REJECTED if self.rejected else 0)
        )

    @property
    def rx_dropped(self) -> int:
        return min(self.decoder.dropped + sum(self.dropped.values()), 0xFFFF)

    def status_frame(self, now: float) -> bytes:
        session = self.session
        age = 0 if self.ack_at is None else min(int((now - self.ack_at) * 1e6), 0xFFFFFFFF)
        left, right = self.encoders()
        status = codec.Status(
            session.seq_ack, age, session.rx_count, self.rx_dropped, left, right, self.battery_mv, self.flags,
            session.challenge,
        )
        seq, self._seq = self._seq, (self._seq + 1) & 0xFFFFFFFF
        return codec.make_status(self.robot_id, seq, clock_us(now), session.epoch, status)

    def pose(self) -> Pose:
        return self.plant.true_poses()[self.name]

    def report(self) -> dict[str, Any]:
        p = self.pose()
        robot = self.plant.robots[self.name]
        return {
            "name": self.name,
            "t": round(self.plant.t, 6),
            "x": p.x,
            "y": p.y,
            "theta": p.theta,
            "wheel_left": robot.w_left,
            "wheel_right": robot.w_right,
            "flags": self.flags,
            "latched": self.latched,
            "watchdog_stop": self.watchdog_stop,
            "watchdog_trips": self.watchdog_trips,
            "watchdog_delay_s": self.watchdog_delay_s,
            "rx_count": self.session.rx_count,
            "epoch": self.session.epoch,
            "commands_applied": self.commands_applied,
            "dropped": {**self.decoder.errors, **self.dropped},
        }


def _wrap_i32(n: int) -> int:
    return (n + 0x80000000) % 0x100000000 - 0x80000000


# -- I/O loop ----------------------------------------------------------------------------


class _ZenohPose:
    """Publishes the pose per ``drivers/zenoh_bus/KEYS.md`` (``labctl/<lab>/pose/<body>``)."""

    def __init__(self, key: str, listen: list[str], connect: list[str]) -> None:
        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(connect))
        self.session = zenoh.open(config)
        self.publisher = self.session.declare_publisher(key)
        self.frame = 0

    def put(self, pose: Pose) -> None:
        self.frame += 1
        sample = {"frame": self.frame, "capture_time": time.monotonic(), "x": pose.x, "y": pose.y, "theta": pose.theta}
        self.publisher.put(json.dumps(sample).encode())

    def close(self) -> None:
        self.publisher.undeclare()
        self.session.close()


def _emit(out: TextIO, obj: dict) -> None:
    out.write(json.dumps(obj) + "\n")
    out.flush()


def _open_port(path: str, baud: int):
    import serial

    try:
        return serial.Serial(path, baud, timeout=0, write_timeout=0, exclusive=True)
    except (serial.SerialException, OSError):
        return None


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    receipts = open(args.receipt_log, "w", buffering=1 << 16) if args.receipt_log else None

    def on_command(frame: codec.Frame, now: float) -> None:
        if receipts is not None:
            receipts.write(f"{frame.seq} {frame.time_us} {time.monotonic_ns() // 1000 & 0xFFFFFFFF}\n")

    robot = EmulatedRobot(
        args.robot_id,
        args.name or f"R{args.robot_id}",
        Pose(args.x, args.y, args.theta),
        WheelGeometry(args.wheel_radius, args.wheel_base, args.wheel_speed_max),
        args.step_s,
        args.counts_per_rev,
        args.battery_mv,
        on_command,
    )
    zpose = _ZenohPose(args.zenoh_pose_key, args.zenoh_listen, args.zenoh_connect) if args.zenoh_pose_key else None
    stopping = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopping.append(True))
    selector = selectors.DefaultSelector()
    port = None
    h = args.step_s
    now = time.monotonic()
    next_step, next_status = now + h, now + codec.STATUS_PERIOD_S
    next_print = now + (1.0 / args.print_hz if args.print_hz > 0 else math.inf)
    next_pose = now + (1.0 / args.pose_hz if zpose else math.inf)
    next_open = now
    deaf_at = now + args.deaf_after_s if args.deaf_after_s > 0 else math.inf

    def write(data: bytes) -> None:
        try:
            os.write(port.fd, data)
        except (BlockingIOError, InterruptedError):
            pass  # a full line drops a STATUS; the next one carries the same information

    try:
        while not stopping:
            now = time.monotonic()
            if port is None and now >= next_open:
                port = _open_port(args.port, args.baud)
                next_open = now + 0.05
                if port is not None:
                    selector.register(port.fd, selectors.EVENT_READ)
                    robot.decoder.reset()
                    _emit(out, {"event": "open", "port": args.port, "pts": os.path.realpath(args.port)})
            deadline = min(next_step, next_status, next_print, next_pose, next_open if port is None else math.inf)
            timeout = max(0.0, deadline - now)
            if port is not None and now < deaf_at:
                events = selector.select(timeout)
                if events:
                    try:
                        data = os.read(port.fd, 4096)
                    except BlockingIOError:
                        data = None
                    except OSError:
                        data = b""
                    if data == b"":
                        selector.unregister(port.fd)
                        port.close()
                        port = None
                        _emit(out, {"event": "lost", "port": args.port})
                    elif data:
                        for reply in robot.receive(data, time.monotonic()):
                            write(reply)
            else:
                time.sleep(timeout)
            now = time.monotonic()
            if now - next_step > 0.5:  # the machine stalled: do not replay half a second at once
                next_step = now
            while now >= next_step:
                robot.step(next_step)
                next_step += h
            if now >= next_status:
                if port is not None:
                    write(robot.status_frame(now))
                next_status = max(next_status + codec.STATUS_PERIOD_S, now)
            if now >= next_print:
                _emit(out, robot.report())
                next_print = max(next_print + 1.0 / args.print_hz, now)
            if now >= next_pose:
                zpose.put(robot.pose())
                next_pose = max(next_pose + 1.0 / args.pose_hz, now)
    finally:
        if port is not None:
            port.close()
        if zpose is not None:
            zpose.close()
        if receipts is not None:
            receipts.close()
        _emit(out, {"event": "final", **robot.report()})
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m labctl.drivers.bluetooth.emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--port", required=True, help="serial device (one end of a socat pty pair)")
    p.add_argument("--robot-id", type=int, required=True, choices=range(0, 255), metavar="0..254")
    p.add_argument("--name", default="", help="body name (default R<id>)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--x", type=float, default=0.0, help="initial x [m]")
    p.add_argument("--y", type=float, default=0.0, help="initial y [m]")
    p.add_argument("--theta", type=float, default=0.0, help="initial heading [rad]")
    p.add_argument("--wheel-radius", type=float, default=0.045, help="[m]")
    p.add_argument("--wheel-base", type=float, default=0.25, help="[m]")
    p.add_argument("--wheel-speed-max", type=float, default=30.0, help="[rad/s]")
    p.add_argument("--step-s", type=float, default=0.005, help="integration step [s]")
    p.add_argument("--counts-per-rev", type=int, default=2048)
    p.add_argument("--battery-mv", type=int, default=7400)
    p.add_argument("--print-hz", type=float, default=0.0, help="print the pose as JSON lines at this rate")
    p.add_argument("--deaf-after-s", type=float, default=0.0,
                   help="stop reading the port this long after start (STATUS still goes out): a link without credits")
    p.add_argument("--receipt-log", default="", help="file: one line 'seq host_time_us receipt_us' per applied COMMAND")
    p.add_argument("--zenoh-pose-key", default="", help="publish the pose on this key (e.g. labctl/lab/pose/R1)")
    p.add_argument("--zenoh-listen", action="append", default=[], help="zenoh endpoint to listen on (repeatable)")
    p.add_argument("--zenoh-connect", action="append", default=[], help="zenoh endpoint to connect to (repeatable)")
    p.add_argument("--pose-hz", type=float, default=100.0, help="zenoh pose rate [Hz]")
    args = p.parse_args(argv)
    if args.step_s <= 0 or args.wheel_radius <= 0 or args.wheel_base <= 0 or args.pose_hz <= 0:
        p.error("--step-s, --wheel-radius, --wheel-base and --pose-hz must be positive")
    return args


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
