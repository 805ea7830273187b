"""``--rerun spawn``: a stand-in ``rerun`` first on PATH records its argv and runs a real Rerun
gRPC server (``rerun --serve-grpc --save``) on the port it was given, so the test sees that the
viewer was launched with the right arguments and that the run (and a replay) connected and
streamed to it. Without a display: one clear line, exit 2, nothing launched."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labctl.telemetry.rerun.viewer import NO_DISPLAY, display_problem, viewer_argv
from tests.conftest import free_port

RERUN_BIN = Path(__import__("rerun_cli").__file__).with_name("rerun")

STANDIN = """#!{python}
import json, os, sys
with open(os.environ["STANDIN_LOG"], "a") as f:
    f.write(json.dumps({{"argv": sys.argv[1:], "pid": os.getpid()}}) + "\\n")
port = sys.argv[sys.argv.index("--port") + 1]
os.execv({real!r}, [{real!r}, "--serve-grpc", "--bind", "127.0.0.1", "--port", port,
                    "--save", os.environ["STANDIN_RRD"]])
"""


@pytest.fixture
def standin(tmp_path):
    """(env for labctl with the stand-in first on PATH and a display, argv log, saved .rrd)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    exe = bin_dir / "rerun"
    exe.write_text(STANDIN.format(python=sys.executable, real=str(RERUN_BIN)))
    exe.chmod(0o755)
    log, rrd = tmp_path / "argv.jsonl", tmp_path / "viewer.rrd"
    env = {**os.environ, "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}", "DISPLAY": ":99",
           "STANDIN_LOG": str(log), "STANDIN_RRD": str(rrd), "RERUN_ANALYTICS": "0", "CI": "1"}
    env.pop("WAYLAND_DISPLAY", None)
    yield env, log, rrd
    for rec in _launches(log):  # the viewer outlives the run by design: stop it here
        _stop(rec["pid"])


def _launches(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def _stop(pid: int, timeout_s: float = 10.0) -> None:
    try:
        os.kill(pid, signal.SIGINT)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _labctl(args: list[str], env: dict, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def _viewer_data(rrd: Path, pid: int) -> set[str]:
    """Stop the stand-in viewer and read the entities it received (its ``--save`` stream has
    no footer when stopped by a signal: read by scanning)."""
    import warnings

    from rerun.chunk import RrdReader

    _stop(pid)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {chunk.entity_path for chunk in RrdReader(rrd).stream()}


def test_run_spawns_the_viewer_and_streams_to_it(standin, tmp_path):
    env, log, rrd = standin
    port = free_port()
    t0 = time.monotonic()
    result = _labctl(["run", "paper-exp1-adrc", "--duration", "2", "--out", str(tmp_path / "s"), "--no-keyboard",
                      "--rerun", f"spawn:{port}"], env)
    wall = time.monotonic() - t0
    assert result.returncode == 0, result.stderr
    launches = _launches(log)
    assert len(launches) == 1, launches
    assert launches[0]["argv"] == viewer_argv("x", port)[1:]
    assert f"native viewer (spawned) on port {port}" in result.stderr
    # no gRPC error spam, no retries at exit
    assert "error" not in result.stderr.lower().replace("errors", ""), result.stderr
    assert wall < 60, f"the run took {wall:.1f} s"
    got = _viewer_data(rrd, launches[0]["pid"])
    assert {"/arena/robots", "/series", "/run"} <= got


def test_replay_spawns_the_viewer_and_returns(standin, tmp_path):
    env, log, rrd = standin
    out = tmp_path / "s"
    made = _labctl(["run", "paper-exp1-adrc", "--duration", "1", "--virtual", "--out", str(out)], env)
    assert made.returncode == 0, made.stderr
    session = next(out.iterdir())
    port = free_port()
    result = _labctl(["replay", str(session), "--rerun", f"spawn:{port}"], env, timeout=60)
    assert result.returncode == 0, result.stderr
    assert "played" in result.stderr
    launches = _launches(log)
    assert len(launches) == 1 and launches[0]["argv"][:2] == ["--port", str(port)]
    assert "/arena/robots" in _viewer_data(rrd, launches[0]["pid"])


@pytest.mark.parametrize("command", ["run", "replay"])
def test_no_display_says_so_in_one_line(standin, tmp_path, command):
    env, log, _ = standin
    env = {k: v for k, v in env.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    if command == "run":
        args = ["run", "paper-exp1-adrc", "--duration", "1", "--virtual", "--out", str(tmp_path / "s"),
                "--rerun", f"spawn:{free_port()}"]
    else:
        out = tmp_path / "s"
        assert _labctl(["run", "paper-exp1-adrc", "--duration", "0.5", "--virtual", "--out", str(out)], env).returncode == 0
        args = ["replay", str(next(out.iterdir())), "--rerun", f"spawn:{free_port()}"]
    t0 = time.monotonic()
    result = _labctl(args, env, timeout=60)
    assert time.monotonic() - t0 < 30
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.splitlines() if NO_DISPLAY in line]
    assert len(lines) == 1, result.stderr
    assert not _launches(log), "nothing is launched without a display"


def test_display_problem():
    assert display_problem({}, "linux") == NO_DISPLAY
    assert display_problem({"DISPLAY": ":0"}, "linux") is None
    assert display_problem({"WAYLAND_DISPLAY": "wayland-0"}, "linux") is None
    assert display_problem({}, "darwin") is None
