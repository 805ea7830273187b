"""The host end of the Bluetooth serial robot link (protocol in ``PROTOCOL.md``).

:class:`BluetoothLink` is a :class:`labctl.runtime.ports.RobotLink` over a serial port
(``/dev/rfcommN``, the Linux view of the robot's SPP link, or a pty in tests), on asyncio
transports from pyserial-asyncio-fast. ``send``/``stop`` encode one frame and hand it to
the non-blocking transport (one write per tick). Each connection is one protocol session
(:class:`~labctl.drivers.bluetooth.host_session.HostSession`, a fresh random epoch). A
background task that always sleeps between rounds sends a HEARTBEAT when idle and watches the
write backlog; the link reopens the port with back-off after it disappears or stalls.

Nothing here blocks or starves the event loop: every buffer is bounded (``max_write_buffer``),
and a far end that stops reading (writes still queued after ``max_backlog_s``, or a STATUS
showing the robot ``max_ack_lag_s`` behind) makes the link drop its backlog, close the port at once
(abort, never a drain) and reconnect; it is down until the robot answers the new session.
Every drop is counted by cause (:meth:`BluetoothLink.fault_counts`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, model_validator

from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.host_session import STATUS_CAUSES, HostSession, NoSession
from labctl.runtime.ports import DriverError, LinkHealth, RobotCommand

log = logging.getLogger(__name__)

STOP_HEADROOM = 4 * codec.MAX_WIRE  # STOPs may exceed max_write_buffer by this much [bytes], no more
CLOSE_DRAIN_S = 0.1  # close(): time given to the final STOP to leave [s]
CLOSE_LOST_S = 0.3  # close(): bound on waiting for the port to be released [s]

#: The link's own counters (``fault_counts`` adds ``rx_<cause>`` for codec.CAUSES).
LINK_CAUSES = (
    "dropped_down",  # frames given while the port was closed or closing
    "dropped_backpressure",  # frames not queued behind a full write buffer
    "dropped_no_session",  # commands while the robot had not answered this session yet
    "rejected",  # non-finite or unencodable commands (sent as STOP instead)
    "wrong_robot",  # STATUS frames from another robot id
    "unexpected",  # valid frames of a type a robot does not send
    *STATUS_CAUSES,  # STATUS of another session, replayed, or acknowledging a frame never sent
    "write_stall",  # trips: bytes still in the write buffer after max_backlog_s
    "ack_stall",  # trips: a STATUS showed the robot max_ack_lag_s behind our writes
    "backlog_bytes_dropped",  # bytes thrown away by those trips and by close()
    "resume_refused",  # the robot stayed latched after our RESUME (stale challenge): resumed again
    "frames_lost",  # frames sent and never received, from the robot's rx_count
    "robot_dropped",  # frames the robot reported dropping (running total of its rx_dropped)
    "reconnects",
)


class BluetoothLinkOptions(BaseModel):
    """A robot on a serial port (Bluetooth SPP through rfcomm, or a pty).

    port: device path; robot_id: the id the robot's firmware answers to (0..254);
    status_timeout_s: the link is down when no STATUS of this session arrived for this long [s];
    heartbeat_s: idle time before a HEARTBEAT [s]; reconnect_min_s / reconnect_max_s:
    back-off bounds when the port is gone or stalls [s]; open_timeout_s: bound on opening the
    port [s]; max_write_buffer: bytes queued in the transport beyond which commands are dropped
    (a stale command is never sent late; STOPs get a few frames more); max_backlog_s: how long
    written bytes may wait in the host's write buffer for the far end to take them [s];
    max_ack_lag_s: how far behind our writes a STATUS may show the robot [s] (by default the
    robot's watchdog: a command older than that is useless to it). Past either bound the link
    is down, its backlog dropped, and it reconnects (a new session).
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
    max_write_buffer: int = Field(default=512, ge=0, le=1 << 20)
    max_backlog_s: float = Field(default=0.05, gt=0.0, le=10.0)
    max_ack_lag_s: float = Field(default=codec.WATCHDOG_S, gt=0.0, le=10.0)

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
        self._session: HostSession | None = None
        self._decoder = codec.StreamDecoder()
        self._next_seq = 0
        self._epoch = 0
        self._last_write = 0.0
        self._backlog_since: float | None = None  # since when the transport's buffer holds bytes
        self._robot_dropped_last: int | None = None
        self._down_reason = "not opened"
        self._trip_reason: str | None = None
        self._backoff = options.reconnect_min_s
        self._closing = False
        self._tasks: list[asyncio.Task] = []
        self._reconnect_task: asyncio.Task | None = None
        self._reported: set[str] = set()
        self.sent = 0
        self.counters: dict[str, int] = dict.fromkeys(LINK_CAUSES, 0)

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
        self._tasks.append(asyncio.get_running_loop().create_task(self._supervise(), name=f"bt-supervise-{self.robot}"))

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
        self._backlog_since = None
        self._trip_reason = None
        self._new_session()
        now = time.monotonic()
        # A lone delimiter ends any partial frame on the robot, then a STOP opens our session.
        self._write(lambda s: b"\x00" + s.stop(now), 1, now, force=True)

    def _new_session(self) -> None:
        epoch = 0
        while epoch in (0, self._epoch):
            epoch = secrets.randbits(32)
        if self._session is not None:
            self._next_seq = self._session.seq
        self._epoch = epoch
        self._session = HostSession(self.robot_id, epoch, self._next_seq, self.counters)

    async def close(self) -> None:
        """Send a final STOP, release the port without waiting for the far end (bounded by
        about CLOSE_DRAIN_S + CLOSE_LOST_S), end the background tasks. Idempotent."""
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
            self._write(lambda s: s.stop(now), 1, now, force=True)
            deadline = now + CLOSE_DRAIN_S
            while _queued(transport) > 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            self._discard(transport, flush=_queued(transport) > 0)
        if protocol is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(protocol.lost), CLOSE_LOST_S)
        self._transport = self._protocol = None
        self._down_reason = "closed"

    # -- tick path (never blocks) ------------------------------------------------------
    def send(self, command: RobotCommand) -> None:
        """One COMMAND frame (preceded by RESUME after a stop) in one non-blocking write."""
        if command.stop:
            self.stop(command)
            return
        session = self._session
        if session is None or not self._writable(force=False):
            return
        left, right = command.wheel_left, command.wheel_right
        now = time.monotonic()
        try:
            data, frames = session.command(now, left, right)
        except NoSession:
            self.counters["dropped_no_session"] += 1
            return
        except codec.ProtocolError as exc:
            self.counters["rejected"] += 1
            self._report("rejected", f"command for {self.robot} not sent, stopping instead: {exc}")
            self.stop(command)
            return
        self._write(lambda s: data, frames, now)

    def stop(self, command: RobotCommand | None = None) -> None:
        """A STOP frame: written while the port is open and the write buffer is not far over
        its bound; the robot latches it."""
        session = self._session
        if session is not None:
            session.need_resume = True
        if self._transport is None:
            return
        now = time.monotonic()
        self._write(lambda s: s.stop(now), 1, now, force=True)

    def health(self) -> LinkHealth:
        now = time.monotonic()
        extra: dict[str, float] = {k: float(v) for k, v in self.fault_counts().items()}
        session = self._session
        status = session.status if session is not None else None
        extra["rtt_max_s"] = session.rtt_max if session is not None else 0.0
        if status is not None:
            extra.update(
                robot_rx_dropped=float(status.rx_dropped),
                encoder_left=float(status.encoder_left),
                encoder_right=float(status.encoder_right),
                battery_v=status.battery_mv / 1000.0,
                robot_flags=float(status.flags),
            )
        where = f"{self.port} (robot id {self.robot_id})"
        transport = self._transport
        if transport is None or transport.is_closing() or session is None:
            up, detail = False, f"{where}: {self._down_reason}"
        elif session.last_status_at is None:
            up, detail = False, f"{where}: open, the robot has not answered this session yet"
        elif now - session.last_status_at > self.options.status_timeout_s:
            up, detail = False, f"{where}: no STATUS for {now - session.last_status_at:.2f} s"
        else:
            up, detail = True, where + _describe_flags(status.flags if status else 0)
        rtt = session.rtt if session is not None else None
        return LinkHealth(up, detail, rtt, self.sent, self.counters["frames_lost"], extra)

    def fault_counts(self) -> dict[str, int]:
        """Running totals by cause since the link was created (never decreasing, non-blocking):
        ``rx_<cause>`` for frames from the robot the codec dropped, then :data:`LINK_CAUSES`."""
        counts = {f"rx_{cause}": n for cause, n in self._decoder.errors.items()}
        counts.update(self.counters)
        return counts

    @property
    def last_seq(self) -> int:
        """The sequence number of the newest frame sent (u32)."""
        return self._session.last_seq if self._session is not None else 0

    @property
    def lost(self) -> int:
        return self.counters["frames_lost"]

    @property
    def reconnects(self) -> int:
        return self.counters["reconnects"]

    @property
    def epoch(self) -> int:
        """The current session's epoch (0 before the first open)."""
        return self._epoch

    # -- writing -------------------------------------------------------------------------
    def _writable(self, force: bool, frames: int = 1) -> bool:
        """Whether a frame may be queued now; counts the drop when not."""
        transport = self._transport
        if transport is None or transport.is_closing() or self._session is None:
            self.counters["dropped_down"] += frames
            return False
        limit = self.options.max_write_buffer + (STOP_HEADROOM if force else 0)
        if transport.get_write_buffer_size() > limit:
            self.counters["dropped_backpressure"] += frames
            return False
        return True

    def _write(self, build, frames: int, now: float, force: bool = False) -> bool:
        """Queue ``build(session)`` (built only when it can be queued, so no sequence number
        is spent on a dropped frame) and watch the backlog it leaves."""
        if not self._writable(force, frames):
            return False
        transport = self._transport
        transport.write(build(self._session))
        self.sent += frames
        self._last_write = now
        self._watch_backlog(transport, now)
        return True

    def _watch_backlog(self, transport: Any, now: float) -> None:
        if transport.get_write_buffer_size() == 0:
            self._backlog_since = None
        elif self._backlog_since is None:
            self._backlog_since = now
        elif now - self._backlog_since > self.options.max_backlog_s:
            self._trip(
                "write_stall",
                f"write backlog of {transport.get_write_buffer_size()} bytes not drained for "
                f"{now - self._backlog_since:.3f} s (the far end is not reading)",
            )

    def _trip(self, cause: str, reason: str) -> None:
        """The far end stopped reading: drop the backlog, release the port now, reconnect."""
        transport = self._transport
        if transport is None or transport.is_closing():
            return
        self.counters[cause] += 1
        self._trip_reason = self._down_reason = f"{reason}; backlog dropped, reconnecting"
        log.warning("bluetooth link to %s: %s", self.robot, self._down_reason)
        self._discard(transport, flush=True)

    def _discard(self, transport: Any, flush: bool) -> None:
        """Close now (abort: never wait for the far end); with ``flush`` throw away what is
        queued, the transport's buffer and the tty's output queue (so closing the port cannot
        wait for it either)."""
        self.counters["backlog_bytes_dropped"] += transport.get_write_buffer_size()
        port = transport.serial
        if flush and port is not None:
            with contextlib.suppress(OSError, ValueError):
                port.reset_output_buffer()
        transport.abort()

    async def _supervise(self) -> None:
        """HEARTBEAT when idle, and the write-backlog watch; sleeps every round."""
        period = max(0.002, min(self.options.heartbeat_s, self.options.max_backlog_s) / 2)
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            transport = self._transport
            if transport is None or transport.is_closing():
                continue
            self._watch_backlog(transport, now)
            if now - self._last_write >= self.options.heartbeat_s and self._session is not None:
                self._write(lambda s: s.heartbeat(now), 1, now)

    # -- reading -------------------------------------------------------------------------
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
            self._on_status(frame, codec.parse_status(frame), now)

    def _on_status(self, frame: codec.Frame, status: codec.Status, now: float) -> None:
        session = self._session
        if session is None or self._transport is None or self._transport.is_closing():
            return
        result = session.on_status(frame, status, now)
        if result.cause == "foreign_session":
            # The robot is in no session or another one (rebooted, another host, a replayed
            # STOP): latch it into ours again; resume only on a challenge it gives us after.
            session.challenge = None
            self._report("foreign_session", f"{self.port}: robot reports session {frame.epoch:#010x}, ours is {session.epoch:#010x}")
            self._write(lambda s: s.stop(now), 1, now, force=True)
            return
        if result.cause:
            self._report(result.cause, f"{self.port}: refused a STATUS ({result.cause})")
            return
        self._backoff = self.options.reconnect_min_s
        last, now_dropped = self._robot_dropped_last, status.rx_dropped
        # a robot that rebooted counts from 0 again
        self.counters["robot_dropped"] += now_dropped - last if last is not None and now_dropped >= last else now_dropped
        self._robot_dropped_last = now_dropped
        if result.ack_lag_s > self.options.max_ack_lag_s:
            self._trip(
                "ack_stall",
                f"the robot had not received a frame sent {result.ack_lag_s:.3f} s before its STATUS "
                "(the far end is not reading)",
            )

    # -- losing and regaining the port ----------------------------------------------------
    def _on_lost(self, protocol: _Protocol, exc: Exception | None) -> None:
        if protocol is not self._protocol:
            return
        self._transport = self._protocol = None
        if self._closing:
            return
        self._down_reason = self._trip_reason or f"port lost ({exc or 'closed'}); reconnecting"
        log.warning("bluetooth link to %s: %s", self.robot, self._down_reason)
        if self._reconnect_task is None or self._reconnect_task.done():
            self._reconnect_task = asyncio.get_running_loop().create_task(
                self._reconnect(), name=f"bt-reconnect-{self.robot}"
            )

    async def _reconnect(self) -> None:
        """Reopen with back-off; the back-off keeps growing until the robot answers a session."""
        attempt = 0
        while not self._closing:
            delay = self._backoff
            self._backoff = min(2 * delay, self.options.reconnect_max_s)
            await asyncio.sleep(delay)
            attempt += 1
            if os.path.exists(self.port):
                try:
                    await self._connect()
                except DriverError as exc:
                    self._down_reason = f"reconnect attempt {attempt} failed: {exc}"
                else:
                    self.counters["reconnects"] += 1
                    log.warning("bluetooth link to %s: %s reopened after %d attempts", self.robot, self.port, attempt)
                    return
            else:
                self._down_reason = f"port is gone; reconnect attempt {attempt}, next in {self._backoff:.2f} s"

    def _report(self, cause: str, message: str) -> None:
        """Log a problem once per cause (counters keep the totals)."""
        if cause not in self._reported:
            self._reported.add(cause)
            log.warning("bluetooth link to %s: %s", self.robot, message)


def _queued(transport: Any) -> int:
    """Bytes written and not yet taken by the far end, as far as the host can see: the
    transport's buffer plus the tty's output queue (TIOCOUTQ; 0 on a pty)."""
    n = transport.get_write_buffer_size()
    port = transport.serial
    if port is not None:
        with contextlib.suppress(OSError, ValueError):
            n += port.out_waiting
    return n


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
