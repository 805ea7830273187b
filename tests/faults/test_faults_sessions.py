"""Issue 10, points 7, 8 (session side) and 4 (interrupted runs): the sessions tools do not trust
their files. Damaged sessions are built for real from a `labctl sim` run (a cut log, a list or
binary session.json, missing files, a magic-bytes-only log) and `labctl sessions` / `labctl
replay` run as child processes; runs are interrupted with real signals; the recorder writes
to a full disk (/dev/full)."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.session.format import SessionError, new_session_dir
from labctl.session.mcap_scan import MAGIC
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from tests.conftest import load, stop_processes

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0", "COLUMNS": "400"}
DURATION_S = 3.0
TICKS = 600


def _labctl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, env=ENV)


def _no_traceback(proc: subprocess.CompletedProcess) -> None:
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr


def _rows(stdout: str) -> dict[str, list[str]]:
    """The `labctl sessions` table as {session folder: cells} (rich's box-drawing rows)."""
    rows: dict[str, list[str]] = {}
    last = None
    for line in stdout.splitlines():
        if not line.startswith("│"):
            continue
        cells = [c.strip() for c in line.strip().strip("│").split("│")]
        if cells[0]:
            last = rows[cells[0]] = cells
        elif last is not None:  # a wrapped row continues
            last[:] = [f"{a} {b}".strip() for a, b in zip(last, cells)]
    return rows


COLUMNS = ("session", "kind", "profile", "robots", "controller", "duration", "ticks", "faults", "state", "detail")


def _row(rows: dict[str, list[str]], name: str) -> dict[str, str]:
    assert name in rows, f"{name} not listed: {sorted(rows)}"
    return dict(zip(COLUMNS, rows[name]))


@pytest.fixture(scope="module")
def sim_folder(tmp_path_factory) -> Path:
    """A real 3 s session from `labctl sim` (child process; 3 s so that the simulator's 200-tick
    batches, truth first, do not skew where a 40 % cut falls)."""
    out = tmp_path_factory.mktemp("simrun")
    proc = _labctl("sim", "paper-exp1-adrc", "--duration", str(DURATION_S), "--out", str(out), "-q")
    assert proc.returncode == 0, proc.stderr
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


def _copy(src: Path, root: Path, name: str) -> Path:
    dst = root / name
    shutil.copytree(src, dst)
    return dst


@pytest.fixture(scope="module")
def damaged_root(sim_folder, tmp_path_factory) -> Path:
    """A sessions folder with one intact session and one of each kind of damage."""
    root = tmp_path_factory.mktemp("sessions")
    _copy(sim_folder, root, "a-intact")
    cut = _copy(sim_folder, root, "b-cut40")
    data = (cut / "log.mcap").read_bytes()
    (cut / "log.mcap").write_bytes(data[: int(0.4 * len(data))])
    (_copy(sim_folder, root, "c-meta-list") / "session.json").write_text("[1, 2, 3]")
    wrong = _copy(sim_folder, root, "d-meta-types")
    meta = json.loads((wrong / "session.json").read_text())
    meta.update(robots=5, ticks="many")
    (wrong / "session.json").write_text(json.dumps(meta))
    (_copy(sim_folder, root, "e-no-meta") / "session.json").unlink()
    (_copy(sim_folder, root, "f-magic-only") / "log.mcap").write_bytes(MAGIC)
    (_copy(sim_folder, root, "g-meta-binary") / "session.json").write_bytes(bytes(range(256)) * 8)
    (_copy(sim_folder, root, "h-no-profile") / "profile.json").unlink()
    (_copy(sim_folder, root, "i-no-log") / "log.mcap").unlink()
    (root / "j-empty-folder").mkdir()
    os.mkfifo(_copy(sim_folder, root, "k-meta-fifo") / "session.json.fifo")
    os.replace(root / "k-meta-fifo" / "session.json.fifo", root / "k-meta-fifo" / "session.json")
    log = _copy(sim_folder, root, "l-log-fifo") / "log.mcap"
    log.unlink()
    os.mkfifo(log)  # nobody ever writes it: reading it would block forever
    return root


@pytest.fixture(scope="module")
def listing(damaged_root) -> dict[str, list[str]]:
    proc = _labctl("sessions", str(damaged_root))
    assert proc.returncode == 0, proc.stderr
    _no_traceback(proc)
    return _rows(proc.stdout)


def test_every_folder_is_listed_damaged_ones_with_what_is_readable(listing):
    assert len(listing) == 12
    intact = _row(listing, "a-intact")
    assert intact["state"] == "completed" and float(intact["duration"]) == pytest.approx(DURATION_S)
    for name, says in [
        ("c-meta-list", "session.json holds list"),
        ("d-meta-types", "field 'robots' is 5"),
        ("e-no-meta", "session.json is missing"),
        ("f-magic-only", "log.mcap"),
        ("g-meta-binary", "not UTF-8"),
        ("h-no-profile", "profile.json is missing"),
        ("i-no-log", "log.mcap is missing"),
        ("k-meta-fifo", "session.json is not a regular file"),
        ("l-log-fifo", "log.mcap is not a regular file"),
    ]:
        row = _row(listing, name)
        assert row["state"] == "damaged" and says in row["detail"], row
    # what is readable of the log is still shown when session.json is unusable
    for name in ("c-meta-list", "d-meta-types", "e-no-meta", "g-meta-binary"):
        assert float(_row(listing, name)["duration"]) == pytest.approx(DURATION_S), name
    assert _row(listing, "f-magic-only")["duration"] == "0.00" and _row(listing, "f-magic-only")["ticks"] == "0"
    assert _row(listing, "i-no-log")["duration"] == "?"
    assert _row(listing, "j-empty-folder")["state"] == "not a session"


def test_a_log_cut_at_40_percent_is_listed_with_40_percent_of_its_duration(listing):
    row = _row(listing, "b-cut40")
    assert row["state"] == "damaged"
    assert 0.3 * DURATION_S <= float(row["duration"]) <= 0.5 * DURATION_S, row
    assert f"of the {TICKS} ticks" in row["detail"] and "readable:" in row["detail"]


def test_replay_of_a_cut_log_says_how_much_it_replayed(damaged_root):
    proc = _labctl("replay", str(damaged_root / "b-cut40"), "-q")
    _no_traceback(proc)
    assert proc.returncode == 5, proc.stderr  # the readable part still replays bit for bit: an incomplete verification
    assert "readable ticks bit for bit" in proc.stderr and f"of the {TICKS} recorded ticks readable" in proc.stderr
    assert "bit for bit" in proc.stderr


@pytest.mark.parametrize("name, says", [
    ("f-magic-only", "nothing readable"),
    ("c-meta-list", "session.json holds list"),
    ("g-meta-binary", "not UTF-8"),
    ("e-no-meta", "session.json is missing"),
    ("h-no-profile", "profile.json is missing"),
    ("i-no-log", "log.mcap is missing"),
    ("k-meta-fifo", "session.json is not a regular file"),
    ("l-log-fifo", "log.mcap is not a regular file"),
])
def test_replay_of_an_unusable_session_is_exit_1_with_a_message(damaged_root, name, says):
    proc = _labctl("replay", str(damaged_root / name), "-q")
    _no_traceback(proc)
    assert proc.returncode == 1, (proc.returncode, proc.stderr)
    assert says in proc.stderr and "reproduces" not in proc.stderr


def test_report_of_an_empty_log_is_exit_1_and_a_missing_folder_exit_2(damaged_root, tmp_path):
    proc = _labctl("report", str(damaged_root / "f-magic-only"), "--out", str(tmp_path / "rep"))
    _no_traceback(proc)
    assert proc.returncode == 1 and "nothing readable" in proc.stderr
    for args in (("sessions", "/nonexistent"), ("replay", "/nonexistent")):
        proc = _labctl(*args)
        _no_traceback(proc)
        assert proc.returncode == 2 and "/nonexistent" in proc.stderr, (args, proc.stderr)


def _run_until(tmp_path: Path, seconds: float) -> tuple[subprocess.Popen, Path]:
    """Start a real-time `labctl run` and wait until its log holds ``seconds`` of ticks."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "30", "--out", str(tmp_path),
         "--no-keyboard", "--no-realtime-priority"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        for folder in (p for p in tmp_path.iterdir() if (p / "log.mcap").is_file()):
            try:
                if read_session(folder).duration_s >= seconds:
                    return proc, folder
            except SessionError:
                pass
    stop_processes([proc])
    raise AssertionError(f"the run never got going: {proc.stderr.read() if proc.stderr else ''}")


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signalled_run_is_recorded_and_listed_as_interrupted(tmp_path, sig, code):
    proc, folder = _run_until(tmp_path, 1.0)
    try:
        proc.send_signal(sig)
        assert proc.wait(timeout=30) == code
    finally:
        stop_processes([proc])
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "interrupted" and meta["exit_code"] == code
    listed = _labctl("sessions", str(tmp_path))
    _no_traceback(listed)
    row = _row(_rows(listed.stdout), folder.name)
    assert row["state"] == "interrupted"
    assert 1.0 <= float(row["duration"]) < 30.0  # the log's, not the profile's 30 s
    assert float(row["duration"]) == pytest.approx(read_session(folder).duration_s, abs=0.01)


def test_a_killed_run_is_listed_unfinished_with_the_logs_duration(tmp_path):
    proc, folder = _run_until(tmp_path, 1.0)
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        stop_processes([proc])
    listed = _labctl("sessions", str(tmp_path))
    _no_traceback(listed)
    row = _row(_rows(listed.stdout), folder.name)
    assert row["state"] == "unfinished (recording)", row
    assert 1.0 <= float(row["duration"]) < 30.0


def test_a_full_disk_never_reaches_the_tick_and_is_reported(tmp_path, capfd):
    """log.mcap on /dev/full: every flush fails with ENOSPC. The run completes (exit 0, not a
    fault), the error is said once and recorded, and the session lists as damaged."""
    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path / "full"
    folder.mkdir()
    (folder / "log.mcap").symlink_to("/dev/full")
    recorder = SessionRecorder(folder, profile, "run")
    clock = VirtualClock()
    source, links, _ = build_drivers(profile, clock)
    daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[recorder])
    outcome = asyncio.run(daemon.run())
    assert outcome.exit_code == EXIT_OK, outcome.reason
    assert "No space left" in recorder.write_error and recorder.lost > 0
    recorder.finalize(exit_code=outcome.exit_code, reason=outcome.reason, faults={"pose_source.stale": 0})
    assert capfd.readouterr().err.count("recording stopped") == 1
    meta = json.loads((folder / "session.json").read_text())
    assert "No space left" in meta["recorder_error"] and meta["faults"]["recorder.write_error"] == 1
    (folder / "log.mcap").unlink()
    (folder / "log.mcap").write_bytes(b"")  # what the full disk kept
    proc = _labctl("sessions", str(tmp_path))
    _no_traceback(proc)
    row = _row(_rows(proc.stdout), "full")
    assert row["state"] == "damaged" and "recording stopped" in row["detail"] and "No space left" in row["detail"]
    assert row["faults"] == f"{recorder.lost + 1} (recorder.lost {recorder.lost})"


def test_finalize_is_safe_after_a_run_that_failed_preflight(tmp_path):
    drivers = {"preflight_timeout_s": 0.1, "pose_source": {"driver": "mock", "poses": {"R3": [0.5, 0.1, 0.0]}},
               "default_link": {"driver": "mock"}}  # R2 and R1 never tracked: pre-flight fails
    profile = load("paper-exp1-adrc", duration_s=1.0, drivers=drivers)
    recorder = SessionRecorder(tmp_path / "pf", profile, "run")
    clock = VirtualClock()
    source, links, _ = build_drivers(profile, clock)
    outcome = asyncio.run(Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[recorder]).run())
    assert outcome.exit_code == 3, outcome.reason
    recorder.finalize(exit_code=outcome.exit_code, reason=outcome.reason)
    recorder.finalize(exit_code=outcome.exit_code, reason=outcome.reason)  # twice is harmless
    meta = json.loads((tmp_path / "pf" / "session.json").read_text())
    assert meta["status"] == "preflight failed" and meta["ticks"] == 0
    listed = _labctl("sessions", str(tmp_path))
    _no_traceback(listed)
    row = _row(_rows(listed.stdout), "pf")
    assert row["state"] == "preflight failed" and row["duration"] == "0.00"
    proc = _labctl("replay", str(tmp_path / "pf"), "-q")
    _no_traceback(proc)
    assert proc.returncode == 1 and "holds no ticks" in proc.stderr and "preflight failed" in proc.stderr


@pytest.mark.parametrize("name", ["../../escape", "..", "a/b", "x\x00y", ""])
def test_session_names_that_would_leave_out_are_refused(tmp_path, name):
    with pytest.raises(SessionError, match="session name"):
        new_session_dir(tmp_path / "out", name)
    assert list(tmp_path.iterdir()) == []


def test_a_session_folder_that_resolves_outside_out_is_refused(tmp_path):
    """A symlink planted in --out under the next session's name (any of the next few seconds)."""
    import datetime as dt

    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    elsewhere.mkdir()
    now = dt.datetime.now(dt.timezone.utc)
    for s in range(-1, 30):
        stamp = (now + dt.timedelta(seconds=s)).strftime("%Y%m%d-%H%M%S")
        (out / f"{stamp}-exp").symlink_to(elsewhere)
    with pytest.raises(SessionError, match="would leave"):
        new_session_dir(out, "exp")
    assert list(elsewhere.iterdir()) == []


def test_labctl_sim_never_writes_a_session_outside_out(tmp_path, exp1_dict):
    import yaml

    exp1_dict.update(name="../../escape", duration_s=0.1)
    path = tmp_path / "evil.yaml"
    path.write_text(yaml.safe_dump(exp1_dict))
    out = tmp_path / "a" / "b"
    proc = _labctl("sim", str(path), "--out", str(out), "-q")
    _no_traceback(proc)
    assert proc.returncode == 2, proc.stderr
    assert not any("escape" in p.name for p in tmp_path.rglob("*")), list(tmp_path.rglob("*"))
