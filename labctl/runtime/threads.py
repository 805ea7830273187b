"""A default executor for the daemon's loop whose threads can never hold the process at exit.

Drivers reach blocking library calls through the loop's default executor (pyserial-asyncio
opens, flushes and closes serial ports there). Such a call can block for as long as the peer
likes — ``tcdrain`` on a tty nobody reads never returns — and the standard
``ThreadPoolExecutor`` is joined both by ``asyncio.run`` (``shutdown_default_executor``) and
at interpreter exit, so one stuck call would hold ``labctl run`` after its robots were stopped
and its session finalised. :class:`DaemonThreadExecutor` runs each call in a daemon thread and
never waits for them at shutdown; the number of calls in flight is bounded.
"""

from __future__ import annotations

import concurrent.futures
import threading
from typing import Any, Callable

from labctl.errors import LabctlError

MAX_IN_FLIGHT = 32
"""Blocking calls running at once; one more is refused (the driver sees the error)."""


class ExecutorFull(LabctlError, RuntimeError):
    """Too many blocking calls are stuck in threads already."""


class DaemonThreadExecutor(concurrent.futures.ThreadPoolExecutor):
    """One daemon thread per call, at most ``max_in_flight`` at once; ``shutdown`` never waits.

    A ``ThreadPoolExecutor`` by type only (``loop.set_default_executor`` accepts nothing else);
    none of the pool's own threads is ever started."""

    def __init__(self, max_in_flight: int = MAX_IN_FLIGHT, name: str = "labctl-blocking") -> None:
        super().__init__(max_workers=1, thread_name_prefix=name)
        self.max_in_flight = max_in_flight
        self.name = name
        self._lock = threading.Lock()
        self._in_flight = 0
        self._shutdown = False
        self.refused = 0

    @property
    def in_flight(self) -> int:
        """Calls started and not yet returned (stuck ones included)."""
        return self._in_flight

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future:
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new calls after shutdown")
            if self._in_flight >= self.max_in_flight:
                self.refused += 1
                raise ExecutorFull(f"{self._in_flight} blocking calls are already running (limit {self.max_in_flight})")
            self._in_flight += 1
        future: concurrent.futures.Future = concurrent.futures.Future()

        def work() -> None:
            try:
                if future.set_running_or_notify_cancel():
                    try:
                        result = fn(*args, **kwargs)
                    except BaseException as exc:  # handed to the awaiting coroutine, as ThreadPoolExecutor does
                        future.set_exception(exc)
                    else:
                        future.set_result(result)
            finally:
                with self._lock:
                    self._in_flight -= 1

        threading.Thread(target=work, name=self.name, daemon=True).start()
        return future

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Refuse new calls; running ones are left to finish (or not) on their daemon threads."""
        with self._lock:
            self._shutdown = True
