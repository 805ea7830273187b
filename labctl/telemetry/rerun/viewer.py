"""``--rerun spawn``: start the native Rerun viewer as a real child process and wait (bounded)
until it listens, so the stream is attached only to a viewer that is there.

rerun-sdk's ``rr.spawn`` is not used: with an explicit ``RecordingStream`` and no global
recording it is a silent no-op ("Rerun is disabled - spawn() call ignored"), and without a
display it blocks for ~11 s before it gives up. Here the display is checked first (one clear
line, :data:`NO_DISPLAY`), the viewer is launched with the arguments ``rr.spawn`` would use,
and a viewer that does not listen within ``wait_s`` is given up on (no gRPC sink is attached,
so nothing retries or spams at exit).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Mapping, Optional

from labctl.errors import LabctlError

NO_DISPLAY = "no display: use --rerun serve or save:PATH"
SPAWN_WAIT_S = 15.0
"""How long [s] a spawned viewer may take to listen on its port (the native viewer starts in ~1–3 s)."""


class ViewerError(LabctlError, RuntimeError):
    """The native viewer cannot be spawned (no display, no executable, it never listened)."""


def display_problem(env: Optional[Mapping[str, str]] = None, platform: str = sys.platform) -> Optional[str]:
    """:data:`NO_DISPLAY` on Linux/BSD without ``DISPLAY`` or ``WAYLAND_DISPLAY``, else None."""
    env = os.environ if env is None else env
    if platform.startswith(("linux", "freebsd", "openbsd")) and not (env.get("DISPLAY") or env.get("WAYLAND_DISPLAY")):
        return NO_DISPLAY
    return None


def viewer_executable() -> Optional[str]:
    """The ``rerun`` executable: first on PATH, else the one beside this Python (a venv's bin)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).with_name("rerun")
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def spawn_problem() -> Optional[str]:
    """Why ``--rerun spawn`` cannot work here (one line), or None."""
    problem = display_problem()
    if problem is None and viewer_executable() is None:
        problem = "no rerun executable on PATH (pip install rerun-sdk): use --rerun serve or save:PATH"
    return problem


def listening(port: int, host: str = "127.0.0.1", timeout_s: float = 0.2) -> bool:
    """True when something accepts TCP connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def viewer_argv(executable: str, port: int, memory_limit: str = "75%", server_memory_limit: str = "1GiB") -> list[str]:
    """The command line of a spawned native viewer (the arguments rerun-sdk's spawn uses)."""
    return [executable, "--port", str(port), "--memory-limit", memory_limit,
            "--server-memory-limit", server_memory_limit, "--expect-data-soon"]


def spawn_viewer(port: int, server_memory_limit: str = "1GiB", wait_s: float = SPAWN_WAIT_S) -> Optional[int]:
    """Start a viewer listening on ``port`` and wait until it listens; its pid, or None when a
    viewer already listens there (it is reused). Raises :class:`ViewerError`.

    The viewer runs in its own session with no terminal output: it outlives the run (the user
    closes it) and a Ctrl-C at the run's terminal does not close it.
    """
    if listening(port):
        return None
    problem = spawn_problem()
    if problem is not None:
        raise ViewerError(problem)
    argv = viewer_argv(viewer_executable() or "rerun", port, server_memory_limit=server_memory_limit)
    try:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True, env={**os.environ, "RERUN_APP_ONLY": "true"})
    except OSError as exc:
        raise ViewerError(f"cannot start the Rerun viewer {argv[0]}: {exc.strerror or exc}") from None
    deadline = time.monotonic() + wait_s
    while not listening(port):
        code = proc.poll()
        if code is not None:
            raise ViewerError(f"the Rerun viewer exited with code {code} before listening on port {port}")
        if time.monotonic() > deadline:
            proc.kill()
            proc.wait()
            raise ViewerError(f"the Rerun viewer did not listen on port {port} within {wait_s:g} s: stopped it")
        time.sleep(0.05)
    return proc.pid
