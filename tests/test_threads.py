"""DaemonThreadExecutor: a blocking call stuck in a thread never holds the loop's shutdown or
the process's exit."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time

import pytest

from labctl.runtime.threads import DaemonThreadExecutor, ExecutorFull


def test_results_and_exceptions_come_back():
    async def main():
        loop = asyncio.get_running_loop()
        loop.set_default_executor(DaemonThreadExecutor())
        ok = await loop.run_in_executor(None, lambda: 6 * 7)
        with pytest.raises(ZeroDivisionError):
            await loop.run_in_executor(None, lambda: 1 / 0)
        return ok

    assert asyncio.run(main()) == 42


def test_calls_in_flight_are_bounded():
    release = threading.Event()
    executor = DaemonThreadExecutor(max_in_flight=2)
    futures = [executor.submit(release.wait) for _ in range(2)]
    with pytest.raises(ExecutorFull):
        executor.submit(release.wait)
    assert executor.refused == 1
    release.set()
    for f in futures:
        f.result(timeout=10)
    deadline = time.monotonic() + 10
    while executor.in_flight and time.monotonic() < deadline:
        time.sleep(0.01)
    assert executor.in_flight == 0


def test_a_stuck_call_does_not_hold_asyncio_run_or_the_interpreter_exit():
    """A child process whose loop leaves a call blocked forever in the executor still exits."""
    code = (
        "import asyncio, threading\n"
        "from labctl.runtime.threads import DaemonThreadExecutor\n"
        "async def main():\n"
        "    loop = asyncio.get_running_loop()\n"
        "    loop.set_default_executor(DaemonThreadExecutor())\n"
        "    stuck = loop.run_in_executor(None, threading.Event().wait)\n"
        "    await asyncio.sleep(0.05)\n"
        "asyncio.run(main())\n"
        "print('exited')\n"
    )
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "exited" in proc.stdout
    assert time.monotonic() - started < 30  # a ThreadPoolExecutor would wait forever
