"""Injected clocks for the tick engine: real time for the lab, virtual time for sims and tests.

All times are seconds on one monotonic axis. A clock has a single waiter at a time (the tick
engine that owns it).
"""

from __future__ import annotations

import ctypes
import math
import os
import time
from enum import Enum
from types import TracebackType
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from labctl.errors import ConfigurationError

if TYPE_CHECKING:  # asyncio is imported where a clock sleeps: `labctl sim` never does (~17 ms of its start)
    import asyncio

__all__ = [
    "Clock",
    "RealTimeClock",
    "TimerMode",
    "VirtualClock",
    "realtime_clock",
    "restore_normal_priority",
    "try_realtime_priority",
]

_TFD_TIMER_ABSTIME = 1
_NS_PER_S = 1_000_000_000


@runtime_checkable
class Clock(Protocol):
    """A monotonic time source the tick engine sleeps on."""

    def now(self) -> float:
        """Current time [s, monotonic]."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Return at (or as soon as possible after) ``deadline`` [s, same axis as ``now``]."""
        ...


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class _TimerFd:
    """A one-shot CLOCK_MONOTONIC ``timerfd`` armed at absolute times (Linux, via ctypes)."""

    def __init__(self) -> None:
        libc = ctypes.CDLL(None, use_errno=True)
        create = libc.timerfd_create
        create.argtypes = [ctypes.c_int, ctypes.c_int]
        create.restype = ctypes.c_int
        settime = libc.timerfd_settime
        settime.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.POINTER(_Itimerspec),
            ctypes.POINTER(_Itimerspec),
        ]
        settime.restype = ctypes.c_int
        fd = create(time.CLOCK_MONOTONIC, os.O_NONBLOCK | os.O_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        self.fd: int = fd
        self._settime = settime
        self._spec = _Itimerspec()
        self._spec_ref = ctypes.byref(self._spec)

    def arm(self, at: float) -> None:
        """Fire once at absolute time ``at`` [s, CLOCK_MONOTONIC]; ``at`` must be positive."""
        sec = int(at)
        nsec = min(int((at - sec) * _NS_PER_S), _NS_PER_S - 1)
        if sec == 0 and nsec == 0:
            nsec = 1
        self._spec.it_value.tv_sec = sec
        self._spec.it_value.tv_nsec = nsec
        self._set()

    def disarm(self) -> None:
        """Stop a pending expiry (a zero it_value disarms the timer)."""
        self._spec.it_value.tv_sec = 0
        self._spec.it_value.tv_nsec = 0
        self._set()

    def drain(self) -> None:
        """Consume a pending expiry count so the fd is no longer readable."""
        try:
            os.read(self.fd, 8)
        except BlockingIOError:
            pass

    def close(self) -> None:
        os.close(self.fd)

    def _set(self) -> None:
        if self._settime(self.fd, _TFD_TIMER_ABSTIME, self._spec_ref, None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")


class TimerMode(str, Enum):
    """How a real-time clock waits for a tick's deadline.

    spin: the timerfd wakes it ``SPIN_LEAD_S`` early and it spins the rest (lateness a few µs;
    costs ``SPIN_LEAD_S / h`` of a core, 10 % at 5 ms, whether the tick needs it or not).
    sleep: the timerfd alone (lateness the kernel's wake-up, ~50–100 µs; no CPU between ticks):
    for processes that do not need µs lateness and share cores with many others (agents).
    """

    spin = "spin"
    sleep = "sleep"


SPIN_LEAD_S = 0.5e-3
"""How long before a deadline [s] a spinning clock stops sleeping."""


def realtime_clock(mode: TimerMode | str = TimerMode.spin) -> RealTimeClock:
    """The real-time clock for ``mode`` (see :class:`TimerMode`)."""
    if TimerMode(mode) == TimerMode.sleep:
        return RealTimeClock(lead_s=0.0, fallback_lead_s=0.0)
    return RealTimeClock(lead_s=SPIN_LEAD_S)


class RealTimeClock:
    """Wall-clock time from ``time.monotonic`` (CLOCK_MONOTONIC on Linux).

    ``sleep_until`` waits on a kernel ``timerfd`` registered with ``loop.add_reader``, armed
    ``lead_s`` before the deadline, then spins the last stretch to the exact deadline. Without
    a timerfd (not Linux, or a loop without ``add_reader``) it waits with ``loop.call_at``,
    armed ``fallback_lead_s`` early to absorb the loop's millisecond rounding, then spins.
    With both leads 0 it only sleeps (:func:`realtime_clock`, ``TimerMode.sleep``). Every call yields to the event loop at least once, even when the deadline has passed.
    Call :meth:`close` (or use ``with``) to release the timerfd.
    """

    def __init__(
        self,
        lead_s: float = SPIN_LEAD_S,
        fallback_lead_s: float = 1.5e-3,
        use_timerfd: bool = True,
    ) -> None:
        for name, value in (("lead_s", lead_s), ("fallback_lead_s", fallback_lead_s)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigurationError(
                    f"RealTimeClock {name} must be a finite number >= 0 s, got {value!r}"
                )
        self._lead_s = float(lead_s)
        self._fallback_lead_s = float(fallback_lead_s)
        self._timer: _TimerFd | None = None
        if use_timerfd:
            try:
                self._timer = _TimerFd()
            except (OSError, AttributeError):
                self._timer = None
        self._waiting: asyncio.Future[None] | None = None
        self._reader_loop: asyncio.AbstractEventLoop | None = None
        self._closed = False

    @property
    def uses_timerfd(self) -> bool:
        """Whether sleeps wait on a kernel timerfd (else ``loop.call_at``)."""
        return self._timer is not None

    def now(self) -> float:
        """Current time [s, CLOCK_MONOTONIC]."""
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        """Return at ``deadline`` [s, CLOCK_MONOTONIC], within the spin's precision."""
        if self._closed:
            raise RuntimeError("RealTimeClock is closed")
        if self._waiting is not None:
            raise RuntimeError("RealTimeClock.sleep_until has one waiter at a time")
        import asyncio

        loop = asyncio.get_running_loop()
        waited = False
        while self._timer is not None and deadline - time.monotonic() > self._lead_s:
            waited = await self._wait_timerfd(loop, deadline - self._lead_s)
        while self._timer is None and deadline - time.monotonic() > self._fallback_lead_s:
            await self._wait_call_at(loop, deadline - self._fallback_lead_s)
            waited = True
        if not waited:
            await asyncio.sleep(0)
        while time.monotonic() < deadline:
            pass

    async def _wait_timerfd(self, loop: asyncio.AbstractEventLoop, at: float) -> bool:
        """Wait on the timerfd until ``at`` [s]; False if this loop cannot watch fds."""
        timer = self._timer
        if timer is None:
            return False
        fut: asyncio.Future[None] = loop.create_future()
        try:
            loop.add_reader(timer.fd, self._on_timer_readable, fut)
        except NotImplementedError:
            timer.close()
            self._timer = None
            return False
        self._waiting = fut
        self._reader_loop = loop
        try:
            timer.arm(at)
            await fut
        finally:
            self._waiting = None
            self._reader_loop = None
            if self._timer is timer:
                loop.remove_reader(timer.fd)
                if not fut.done() or fut.cancelled():
                    timer.disarm()
                    timer.drain()
        return True

    async def _wait_call_at(self, loop: asyncio.AbstractEventLoop, at: float) -> None:
        fut: asyncio.Future[None] = loop.create_future()
        handle = loop.call_at(loop.time() + (at - time.monotonic()), _resolve, fut)
        self._waiting = fut
        try:
            await fut
        finally:
            self._waiting = None
            handle.cancel()

    def _on_timer_readable(self, fut: asyncio.Future[None]) -> None:
        if self._timer is not None:
            self._timer.drain()
        _resolve(fut)

    def close(self) -> None:
        """Release the timerfd; a pending sleeper gets RuntimeError. Idempotent."""
        if self._closed:
            return
        self._closed = True
        timer, self._timer = self._timer, None
        loop = self._reader_loop
        if timer is not None and loop is not None and not loop.is_closed():
            loop.remove_reader(timer.fd)
        if self._waiting is not None and not self._waiting.done():
            self._waiting.set_exception(RuntimeError("RealTimeClock closed while sleeping"))
        if timer is not None:
            timer.close()

    def __enter__(self) -> RealTimeClock:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class VirtualClock:
    """Simulated time [s] that moves only when slept on or advanced; never really sleeps.

    ``sleep_until`` jumps to the deadline (if it is ahead) and yields to the event loop once,
    so a run goes as fast as the CPU allows. ``advance`` moves time forward by hand, e.g. inside
    a tick to emulate a slow computation or a stalled machine.
    """

    def __init__(self, start: float = 0.0) -> None:
        if not math.isfinite(start):
            raise ConfigurationError(f"VirtualClock start must be finite, got {start!r}")
        self._now = float(start)

    def now(self) -> float:
        """Current virtual time [s]."""
        return self._now

    async def sleep_until(self, deadline: float) -> None:
        """Set the time to ``deadline`` [s] if it is later than now, then yield once."""
        if deadline > self._now:
            self._now = float(deadline)
        import asyncio

        await asyncio.sleep(0)

    def advance(self, dt: float) -> None:
        """Move time forward by ``dt`` [s, finite, >= 0]."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ConfigurationError(
                f"VirtualClock.advance dt must be finite and >= 0 s, got {dt!r}"
            )
        self._now += dt

    def close(self) -> None:
        """Nothing to release; present so both clocks are closed the same way."""

    def __enter__(self) -> VirtualClock:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def try_realtime_priority(priority: int = 10) -> bool:
    """Put the calling thread under SCHED_FIFO at ``priority``; True if it worked, never raises.

    Linux applies this to the calling thread only; threads it starts afterwards inherit it.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError, OverflowError):
        return False
    return True


def restore_normal_priority() -> bool:
    """Put the calling thread back under SCHED_OTHER; True if it worked, never raises."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError, ValueError):
        return False
    return True
