"""Parent-side handling of one mocap child process: start it with its frame pipe, end it with
bounded waits, read its descriptors without blocking. No threads, no state of the source."""

from __future__ import annotations

import json
import os
import subprocess
from typing import Optional

CHILD_MODULE = "labctl.drivers.mocap.child"
KILL_WAIT_S = 0.3
"""After SIGKILL, wait at most this long [s] for the child (one in D state is left to the kernel)."""


def spawn(python: str, spec: dict) -> tuple[subprocess.Popen, int, int]:
    """Start ``python -m labctl.drivers.mocap.child``; (process, frame pipe read end, log fd).

    ``spec`` is the child's JSON spec without ``fd`` (added here). OSError if it cannot start.
    Both descriptors are non-blocking; the caller closes the pipe and ``reap`` the process.
    """
    r, w = os.pipe()
    try:
        proc = subprocess.Popen(
            [python, "-m", CHILD_MODULE, json.dumps({**spec, "fd": w})],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            pass_fds=(w,),
            close_fds=True,
        )
    except OSError:
        os.close(r)
        raise
    finally:
        os.close(w)
    assert proc.stdout is not None  # stdout=PIPE
    log_fd = proc.stdout.fileno()
    os.set_blocking(log_fd, False)
    os.set_blocking(r, False)
    return proc, r, log_fd


def reap(proc: subprocess.Popen, terminate_timeout_s: float) -> bytes:
    """End ``proc``: SIGTERM, SIGKILL after ``terminate_timeout_s``, bounded waits; returns what
    was left unread on its log pipe (which is closed)."""
    if proc.poll() is None:
        proc.terminate()
        if wait(proc, terminate_timeout_s) is None:
            proc.kill()
            wait(proc, KILL_WAIT_S)
    if proc.stdout is None:
        return b""
    try:
        return read(proc.stdout.fileno()) or b""
    finally:
        proc.stdout.close()


def read(fd: int) -> bytes | None:
    """Up to 64 KiB; b"" at EOF (or a dead descriptor), None if nothing is there yet."""
    try:
        return os.read(fd, 65536)
    except BlockingIOError:
        return None
    except OSError:
        return b""


def wait(proc: subprocess.Popen, timeout: float) -> Optional[int]:
    """The exit code, or None if ``proc`` is still running after ``timeout`` [s]."""
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        return None


def stopped(pid: int) -> bool:
    """True when process ``pid`` is stopped by a signal (Linux ``/proc``; False elsewhere)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (OSError, IndexError):
        return False


def describe_rc(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        return f"killed by signal {-rc}"
    return f"exit code {rc}"
