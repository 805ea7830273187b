"""The host end of the Bluetooth serial robot link (protocol in ``PROTOCOL.md``).

:class:`BluetoothLink` is a :class:`labctl.runtime.ports.RobotLink` over a serial port
(``/dev/rfcommN``, the Linux view of the robot's SPP link, or a pty in tests), on asyncio
transports from pyserial-asyncio-fast. ``send``/``stop`` encode one frame and hand it to
the non-blocking transport (one write per tick); a background task sends a HEARTBEAT when
idle and reopens the port with back-off after it disappears. Health: up while the port is
open and the robot's STATUS keeps arriving; round trip from STATUS ``seq_ack``; loss from
the robot's ``rx_count``; drop counters by cause in ``extra``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, model_validator

from labctl.drivers.bluetooth import codec
from labctl.runtime.ports import DriverError, LinkHealth, RobotCommand

log = logging.getLogger(__name__)

_RING = 1024  # send times kept for round-trip matching, by sequence number


def wire_time_us() -> int:
    """The host's sender time: CLOCK_MONOTONIC in µs, modulo 2³² (PROTOCOL.md)."""
    return (time.monotonic_ns() // 1000) & 0xFFFFFFFF


class BluetoothLinkOptions(BaseModel):
    """A robot on a serial port (Bluetooth SPP through rfcomm, or a pty).

    port: device path; robot_id: the id the robot's firmware answers to (0..254);
    status_timeout_s: the link is down when no STATUS arrived for this long [s];
    heartbeat_s: idle time before a HEARTBEAT [s]; reconnect_min_s / reconnect_max_s:
    back-off bounds when the port is gone [s]; open_timeout_s: bound on opening the port [s];
    max_write_buffer: bytes queued in the transport beyond which commands are dropped
    (a stale command is never sent late; STOP always goes out).
    """

    model_config = ConfigDict(extra="forbid")
    driver: Literal["bluetooth"] = "bluetooth"
    port: str = Field(min_length=1)
    robot_id: int = Field(ge=0, le=254)
    baud: int = Field(default=115200, gt=0)
    status_timeout_s: PositiveFloat = 0.5
    heartbeat_s: PositiveFloat = codec.HEARTBEAT_IDLE_S
    reconnect_min_s: PositiveFloat = 0.1
    reconnect_max_s: PositiveFloat = 2.0
    open_timeout_s: PositiveFloat = 5.0
    max_write_buffer: int = Field(default=512, ge=0)

    @model_validator(mode="after")
    def _backoff(self) -> "BluetoothLinkOptions":
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError(
                f"reconnect_max_s ({self.reconnect_max_s}) must be >= reconnect_min_s ({self.reconnect_min_s})"
            )
        return self


class _Protocol(asyncio.Protocol):
    def __init__(self, link: "BluetoothLink") -> None:
        self.link = link
        self.lost: asyncio.Future = asyncio.get_running_loop().create_future()

    def data_received(self, data: bytes) -> None:
        self.link._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.lost.done():
            self.lost.set_result(exc)
        self.link._on_lost(self, exc)


class BluetoothLink:
    """One robot over a serial port. Create with the options; ``await open()`` before use."""

    def __init__(self, robot: str, options: BluetoothLinkOptions) -> None:
        self.robot = robot
        self.options = options
        self.port = options.port
        self.robot_id = options.robot_id
        self._transport: Any = None
        self._protocol: _Protocol | None = None
        self._decoder = codec.StreamDecoder()
        self._seq = 0
        self._sent_seq = [-1] * _RING
        self._sent_at = [0.0] * _RING
        self._need_resume = True
        self._last_write = 0.0
        self._last_status_at: float | None = None
        self._status: codec.Status | None = None
        self._baseline: tuple[int, int] | None = None  # (seq_ack, rx_count) of the previous STATUS
        self._connect_seq = 0  # the first sequence number of the current connection
        self.seq_ack: int | None = None  # the newest of this connection's frames the robot acknowledged
        self._rtt: float | None = None
        self._rtt_max = 0.0
        self._down_reason = "not opened"
        self._closing = False
        self._tasks: list[asyncio.Task] = []
        self._reconnect_task: asyncio.Task | None = None
        self._reported: set[str] = set()
        self.sent = 0
        self.lost = 0
        self.reconnects = 0
        self.counters: dict[str, int] = {
            "dropped_down": 0,  # commands given while the port was closed
            "dropped_backpressure": 0,  # commands not queued behind a full write buffer
            "rejected": 0,  # non-finite or unencodable commands (sent as STOP instead)
            "wrong_robot": 0,  # STATUS frames from another robot id
            "unexpected": 0,  # valid frames of a type a robot does not send
        }

    # -- lifecycle ---------------------------------------------------------------------
    async def open(self) -> None:
        """Open the port (DriverError naming it when it does not exist or cannot be opened)."""
        if not os.path.exists(self.port):
            raise DriverError(
                f"bluetooth link to {self.robot}: port {self.port} does not exist "
                "(is the robot paired and bound with `rfcomm bind`?)"
            )
        self._closing = False
        await self._connect()
        self._tasks.append(asyncio.get_running_loop().create_task(self._heartbeat(), name=f"bt-heartbeat-{self.robot}"))

    async def _connect(self) -> None:
        import serial  # heavy optional imports only when the driver is used
        import serial_asyncio_fast

        loop = asyncio.get_running_loop()
        try:
            transport, protocol = await asyncio.wait_for(
                serial_asyncio_fast.create_serial_connection(
                    loop, lambda: _Protocol(self), self.port, baudrate=self.options.baud, exclusive=True
                ),
                self.options.open_timeout_s,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverError(f"bluetooth link to {self.robot}: cannot open {self.port}: {exc}") from None
        except asyncio.TimeoutError:
            raise DriverError(
                f"bluetooth link to {self.robot}: opening {self.port} took longer than {self.options.open_timeout_s} s"
            ) from None
        self._transport, self._protocol = transport, protocol
        self._decoder.reset()
        self._last_status_at = None
        self._baseline = None
        self._need_resume = True
        self._connect_seq = self._seq
        now = time.monotonic()
        # A lone delimiter ends any partial frame on the robot, then a STOP latches it.
        self._write(b"\x00" + self._frame(codec.FrameType.STOP, now), 1, now, force=True)

    async def close(self) -> None:
        """Send a final STOP, close the port, end the background tasks (idempotent)."""
        self._closing = True
        tasks = self._tasks + ([self._reconnect_task] if self._reconnect_task else [])
        self._tasks, self._reconnect_task = [], None
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        transport, protocol = self._transport, self._protocol
        if transport is not None and not transport.is_closing():
            now = time.monotonic()
            self._write(self._frame(codec.FrameType.STOP, now), 1, now, force=True)
            transport.close()
            if protocol is not None:
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(asyncio.shield(protocol.lost), 1.0)
        self._transport = self._protocol = None
        self._down_reason = "closed"

    # -- tick path (never blocks) ------------------------------------------------------
    def send(self, command: RobotCommand) -> None:
        """One COMMAND frame (preceded by RESUME after a stop) in one non-blocking write."""
        if command.stop:
            self.stop(command)
            return
        if self._transport is None:
            self.counters["dropped_down"] += 1
            return
        left, right = command.wheel_left, command.wheel_right
        now = time.monotonic()
        try:
            if not (math.isfinite(left) and math.isfinite(right)):
                raise codec.ProtocolError(f"non-finite wheel speeds ({left}, {right})")
            resume = self._frame(codec.FrameType.RESUME, now) if self._need_resume else b""
            data = resume + codec.make_command(self.robot_id, self._next_seq(now), wire_time_us(), left, right)
        except codec.ProtocolError as exc:
            self.counters["rejected"] += 1
            self._report("rejected", f"command for {self.robot} not sent, stopping instead: {exc}")
            self.stop(command)
            return
        if self._write(data, 2 if resume else 1, now):
            self._need_resume = False

    def stop(self, command: RobotCommand | None = None) -> None:
        """A STOP frame: always written while the port is open; the robot latches it."""
        self._need_resume = True
        if self._transport is None:
            return
        now = time.monotonic()
        self._write(self._frame(codec.FrameType.STOP, now), 1, now, force=True)

    def health(self) -> LinkHealth:
        now = time.monotonic()
        extra: dict[str, float] = {f"rx_{cause}": float(n) for cause, n in self._decoder.errors.items()}
        extra.update({k: float(v) for k, v in self.counters.items()})
        extra["reconnects"] = float(self.reconnects)
        extra["rtt_max_s"] = self._rtt_max
        status = self._status
        if status is not None:
            extra.update(
                robot_rx_dropped=float(status.rx_dropped),
                encoder_left=float(status.encoder_left),
                encoder_right=float(status.encoder_right),
                battery_v=status.battery_mv / 1000.0,
                robot_flags=float(status.flags),
            )
        where = f"{self.port} (robot id {self.robot_id})"
        if self._transport is None:
            up, detail = False, f"{where}: {self._down_reason}"
        elif self._last_status_at is None:
            up, detail = False, f"{where}: open, no STATUS from the robot yet"
        elif now - self._last_status_at > self.options.status_timeout_s:
            up, detail = False, f"{where}: no STATUS for {now - self._last_status_at:.2f} s"
        else:
            up, detail = True, where + _describe_flags(status.flags if status else 0)
        return LinkHealth(up, detail, self._rtt, self.sent, self.lost, extra)

    @property
    def last_seq(self) -> int:
        """The sequence number of the newest frame sent (u16)."""
        return (self._seq - 1) & 0xFFFF

    # -- internals -----------------------------------------------------------------------
    def _next_seq(self, now: float) -> int:
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF
        i = seq % _RING
        self._sent_seq[i] = seq
        self._sent_at[i] = now
        return seq

    def _frame(self, type: codec.FrameType, now: float) -> bytes:
        return codec.encode_frame(type, self.robot_id, self._next_seq(now), wire_time_us())

    def _write(self, data: bytes, frames: int, now: float, force: bool = False) -> bool:
        transport = self._transport
        if transport is None or transport.is_closing():
            self.counters["dropped_down"] += frames
            return False
        if not force and transport.get_write_buffer_size() > self.options.max_write_buffer:
            self.counters["dropped_backpressure"] += frames
            return False
        transport.write(data)
        self.sent += frames
        self._last_write = now
        return True

    async def _heartbeat(self) -> None:
        period = self.options.heartbeat_s
        while True:
            wait = self._last_write + period - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
                continue
            now = time.monotonic()
            if self._transport is not None:
                self._write(self._frame(codec.FrameType.HEARTBEAT, now), 1, now)
            else:
                self._last_write = now

    def _on_data(self, data: bytes) -> None:
        before = self._decoder.dropped
        frames = self._decoder.feed(data)
        if self._decoder.dropped != before:
            for cause, message in self._decoder.last_error.items():
                self._report(f"rx_{cause}", f"{self.port}: dropped a frame from the robot ({message})")
        now = time.monotonic()
        for frame in frames:
            if frame.type != codec.FrameType.STATUS:
                self.counters["unexpected"] += 1
                continue
            if frame.robot_id != self.robot_id:
                self.counters["wrong_robot"] += 1
                self._report("wrong_robot", f"{self.port}: STATUS from robot id {frame.robot_id}, expected {self.robot_id}")
                continue
            self._on_status(codec.parse_status(frame), now)

    def _on_status(self, status: codec.Status, now: float) -> None:
        self._status = status
        self._last_status_at = now
        # Round trip and loss only from a STATUS acknowledging a frame of this connection
        # (a robot that has heard nothing yet sends rx_count 0).
        since_connect = (status.seq_ack - self._connect_seq) & 0xFFFF
        if status.rx_count == 0 or since_connect >= ((self._seq - self._connect_seq) & 0xFFFF):
            return
        i = status.seq_ack % _RING
        if self._sent_seq[i] == status.seq_ack:
            rtt = now - self._sent_at[i] - status.ack_age_us * 1e-6
            if rtt >= 0.0:
                self._rtt = rtt
                self._rtt_max = max(self._rtt_max, rtt)
        if self._baseline is not None:
            d_seq = (status.seq_ack - self._baseline[0]) & 0xFFFF
            d_rx = (status.rx_count - self._baseline[1]) & 0xFFFF
            if d_seq < 0x8000 and d_rx <= d_seq:
                self.lost += d_seq - d_rx
        self._baseline = (status.seq_ack, status.rx_count)
        self.seq_ack = status.seq_ack

    def _on_lost(self, protocol: _Protocol, exc: Exception | None) -> None:
        if protocol is not self._protocol:
            return
        self._transport = self._protocol = None
        if self._closing:
            return
        self._down_reason = f"port lost ({exc or 'closed'}); reconnecting"
        log.warning("bluetooth link to %s: %s", self.robot, self._down_reason)
        if self._reconnect_task is None or self._reconnect_task.done():
            self._reconnect_task = asyncio.get_running_loop().create_task(
                self._reconnect(), name=f"bt-reconnect-{self.robot}"
            )

    async def _reconnect(self) -> None:
        delay = self.options.reconnect_min_s
        attempt = 0
        while not self._closing:
            await asyncio.sleep(delay)
            attempt += 1
            if os.path.exists(self.port):
                try:
                    await self._connect()
                except DriverError as exc:
                    self._down_reason = f"reconnect attempt {attempt} failed: {exc}"
                else:
                    self.reconnects += 1
                    log.warning("bluetooth link to %s: %s reopened after %d attempts", self.robot, self.port, attempt)
                    return
            else:
                self._down_reason = f"port is gone; reconnect attempt {attempt}, next in {min(2 * delay, self.options.reconnect_max_s):.2f} s"
            delay = min(2 * delay, self.options.reconnect_max_s)

    def _report(self, cause: str, message: str) -> None:
        """Log a problem once per cause (counters keep the totals)."""
        if cause not in self._reported:
            self._reported.add(cause)
            log.warning("bluetooth link to %s: %s", self.robot, message)


def _describe_flags(flags: int) -> str:
    names = [
        name
        for bit, name in (
            (codec.FLAG_LATCHED_STOP, "latched stop"),
            (codec.FLAG_WATCHDOG_STOP, "watchdog stop"),
            (codec.FLAG_LOW_BATTERY, "low battery"),
            (codec.FLAG_REJECTED, "rejected a command"),
        )
        if flags & bit
    ]
    return f" [{', '.join(names)}]" if names else ""


def create(options: BluetoothLinkOptions, context: Any, robot: str) -> BluetoothLink:
    """The registry factory: one link per robot (wheel speeds come computed in RobotCommand)."""
    return BluetoothLink(robot, options)
