"""Sessions: recording as it happens, reading back (even after SIGKILL), replay and report."""

from __future__ import annotations

import asyncio
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from labctl.drivers.mock import RecordingLink

from labctl.errors import LabctlError
from labctl.profile import parse_profile
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import Daemon
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.session.replay import verify, what_if
from labctl.sim.experiment import simulate
from tests.conftest import load

ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


def _labctl(*args, timeout=180):
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, env=ENV)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sessions") / "exp1"
    profile = load("paper-exp1-adrc")
    recorder = SessionRecorder(folder, profile, "sim")
    log = simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return folder, log


def test_session_round_trip_and_bit_for_bit_replay_of_30s_three_robot_run(sim_session):
    folder, log = sim_session
    session = read_session(folder)
    assert not session.truncated
    assert len(session.ticks) == 6000 and session.profile.name == "paper-exp1-adrc"
    assert session.meta["status"] == "completed" and session.meta["recorder_drops"] == 0
    runlog = session.to_runlog()
    assert runlog.command.tobytes() == log.command.tobytes()
    assert runlog.error.tobytes() == log.error.tobytes()
    t0 = time.perf_counter()
    result = verify(session)
    wall = time.perf_counter() - t0
    assert result.identical and result.ticks == 6000 and result.commands == 18000
    print(f"verify of 30 s replay: {wall:.3f} s ({30.0 / wall:.0f}x real time)")


def test_replay_names_the_first_divergence(sim_session, tmp_path):
    folder, _ = sim_session
    session = read_session(folder)
    session.ticks[1234]["applied"]["R2"][0] += 1e-12
    result = verify(session)
    assert not result.identical
    assert result.divergence.tick == 1234 and result.divergence.robot == "R2"


def test_what_if_pi_on_recorded_inputs(sim_session):
    folder, log = sim_session
    session = read_session(folder)
    data = session.profile.model_dump(mode="json")
    data["controller"] = "pi"
    alt = what_if(session, parse_profile(data))
    assert alt.command.shape == log.command.shape
    assert (alt.command != log.command).any()


def test_cli_replay_report_and_sessions(sim_session, tmp_path):
    folder, _ = sim_session
    before = _sha(folder / "log.mcap")
    proc = _labctl("replay", str(folder), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "bit for bit" in proc.stderr
    proc = _labctl("replay", str(folder), "--controller", "pi", "-q")
    assert proc.returncode == 0, proc.stderr
    assert "what-if pi" in proc.stdout
    proc = _labctl("report", str(folder), "--out", str(tmp_path / "rep"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "rep" / "paths.png").is_file() and (tmp_path / "rep" / "metrics.json").is_file()
    proc = _labctl("sessions", str(folder.parent))
    assert proc.returncode == 0 and "paper-exp1-adrc" in proc.stdout
    assert _sha(folder / "log.mcap") == before


def test_bad_sessions_get_clear_messages_and_are_not_modified(sim_session, tmp_path):
    folder, _ = sim_session
    # not a session
    proc = _labctl("replay", str(tmp_path))
    assert proc.returncode == 2 and "not a labctl session" in proc.stderr and "Traceback" not in proc.stderr
    # newer format
    newer = tmp_path / "newer"
    newer.mkdir()
    for name in ("profile.json", "log.mcap"):
        (newer / name).write_bytes((folder / name).read_bytes())
    meta = json.loads((folder / "session.json").read_text())
    meta["format_version"] = 99
    (newer / "session.json").write_text(json.dumps(meta))
    proc = _labctl("report", str(newer))
    assert proc.returncode == 2 and "newer labctl" in proc.stderr
    # corrupted in the middle: readable part kept, says how much
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("profile.json", "session.json"):
        (broken / name).write_bytes((folder / name).read_bytes())
    data = bytearray((folder / "log.mcap").read_bytes())
    middle = len(data) // 2
    data[middle : middle + 64] = b"\xff" * 64
    (broken / "log.mcap").write_bytes(bytes(data))
    digest = _sha(broken / "log.mcap")
    session = read_session(broken)
    assert session.truncated and 0 < len(session.ticks) < 6000
    proc = _labctl("replay", str(broken), "-q")
    assert "truncated" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.returncode == 5, proc.stderr  # the readable part still replays bit for bit: an incomplete verification
    assert _sha(broken / "log.mcap") == digest
    # garbage only
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    for name in ("profile.json", "session.json"):
        (garbage / name).write_bytes((folder / name).read_bytes())
    (garbage / "log.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(LabctlError, match="nothing readable"):
        read_session(garbage)


def test_sigkilled_run_leaves_a_readable_session(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "20", "--out", str(tmp_path),
         "--no-keyboard", "--no-realtime-priority"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV,
    )
    try:
        deadline = time.monotonic() + 60
        reached = None
        while time.monotonic() < deadline and reached is None:
            time.sleep(0.2)
            folders = [p for p in tmp_path.iterdir() if (p / "log.mcap").is_file()]
            if folders:
                try:
                    s = read_session(folders[0])
                except LabctlError:
                    continue
                if s.duration_s >= 2.0:
                    reached = (s.duration_s, time.monotonic(), folders[0])
        assert reached is not None, "the run never got going"
        time.sleep(1.0)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    d0, w0, folder = reached
    expected = d0 + (killed_at - w0)
    session = read_session(folder)
    assert session.meta["status"] == "recording"  # never finalized
    assert session.duration_s >= expected - 1.0, (session.duration_s, expected)
    assert verify(session).identical
    report = _labctl("report", str(folder), "--out", str(tmp_path / "rep"))
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "rep" / "formation.png").is_file()


def test_replay_pose_source_feeds_the_recorded_frames(sim_session):
    folder, _ = sim_session
    profile = load("paper-exp1-adrc", duration_s=1.0)
    data = profile.model_dump(mode="json")
    data["drivers"]["pose_source"] = {"driver": "replay", "session": str(folder)}
    data["drivers"]["default_link"] = {"driver": "mock"}
    profile = parse_profile(data)
    from labctl.runtime.assembly import build_drivers

    clock = VirtualClock()
    source, links, _ = build_drivers(profile, clock)
    outcome = asyncio.run(Daemon(profile, clock, source, links, install_signal_handlers=False).run())
    assert outcome.exit_code == 0, outcome.reason
    recorded = read_session(folder)
    assert outcome.log.pose_measured[10, 0, 0] == recorded.frame(10).poses["R3"].x
    assert all(isinstance(link, RecordingLink) and link.commands for link in links.values())


def test_a_session_without_faults_keeps_the_old_finalize_call(sim_session):
    folder, _ = sim_session
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "completed" and meta["faults"] == {} and meta["first_tick"] == 0
    assert meta["recorded_duration_s"] == pytest.approx(30.0)


@pytest.mark.parametrize("code, status", [(0, "completed"), (1, "diverged"), (3, "preflight failed"), (4, "fault"),
                                          (130, "interrupted"), (143, "interrupted"), (7, "ended (exit 7)"), (None, "ended")])
def test_the_recorded_status_follows_the_exit_code(code, status):
    from labctl.session.format import status_of

    assert status_of(code) == status


def test_faults_are_recorded_and_shown_by_sessions_replay_and_report(tmp_path):
    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path / "root" / "faulty"
    recorder = SessionRecorder(folder, profile, "run")
    simulate(profile, recorder=recorder)
    faults = {"link.R1.dropped_backpressure": 9, "pose_source.stale": 3, "safety.frame counter did not increase": 0}
    recorder.finalize(exit_code=130, reason="SIGINT", faults=faults)
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "interrupted" and meta["faults"] == faults
    proc = _labctl("sessions", str(folder.parent))
    assert proc.returncode == 0, proc.stderr
    line = next(row for row in proc.stdout.splitlines() if "faulty" in row)
    assert "12 (link.R1.dropped_backpressure 9)" in line and "interrupted" in line and "1.00" in line
    proc = _labctl("replay", str(folder), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "session interrupted: SIGINT; 12 faults recorded: link.R1.dropped_backpressure ×9, pose_source.stale ×3" in proc.stderr
    proc = _labctl("report", str(folder), "--out", str(tmp_path / "rep"))
    assert proc.returncode == 0, proc.stderr
    (entry,) = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert entry["faults_total"] == 12 and entry["faults"]["pose_source.stale"] == 3 and entry["state"] == "interrupted"
    assert entry["duration_s"] == pytest.approx(1.0)


def test_a_record_of_the_wrong_shape_ends_the_readable_part(tmp_path):
    from labctl.session.format import TOPIC_TICK

    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path / "odd"
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder._put(TOPIC_TICK, 200, 1.0, {"tick": 200, "t": 1.0, "now": 1.0, "link_up": {}, "applied": {"R1": "fast"}, "robots": {}})
    recorder.finalize(exit_code=0, reason="test")
    session = read_session(folder)
    assert session.truncated and "malformed" in session.problem and len(session.ticks) == 200
    proc = _labctl("replay", str(folder), "-q")
    assert proc.returncode == 5 and "Traceback" not in proc.stderr, proc.stderr  # an incomplete verification
    assert "of the 200 readable ticks bit for bit" in proc.stderr and "the log is cut after tick 199" in proc.stderr


def test_session_files_are_read_bounded_and_type_checked(tmp_path):
    from labctl.session.files import SessionDamaged, read_json_file, read_meta

    cases = {
        "huge.json": b" " * (5 << 20),
        "deep.json": b"[" * 100_000 + b"]" * 100_000,
        "digits.json": b"1" * 5000,
        "binary.json": b"\x00\xff\xfe" * 10,
        "empty.json": b"",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(SessionDamaged, match=name):
            read_json_file(tmp_path / name)
    base = json.loads(json.dumps({"format": "labctl-session", "format_version": 1, "status": "completed"}))
    for field, value, says in [("robots", "R1", "a list of names"), ("ticks", -1, "whole number"), ("faults", {"x": "3"}, "cause: count"),
                               ("tick_s", 0, "period > 0"), ("exit_code", True, "whole number"), ("reason", 5, "text")]:
        (tmp_path / "session.json").write_text(json.dumps({**base, field: value}))
        with pytest.raises(SessionDamaged, match=f"field '{field}'.*{says}"):
            read_meta(tmp_path)


def test_session_fields_a_replay_uses_must_agree_with_the_profile(sim_session, tmp_path):
    import shutil

    folder, _ = sim_session
    for field, value, says in [("controlled", ["R9"], "R9"), ("leader_chain", "sideways", "'full' or 'direct'")]:
        bad = tmp_path / field
        shutil.copytree(folder, bad)
        meta = json.loads((bad / "session.json").read_text())
        meta[field] = value
        (bad / "session.json").write_text(json.dumps(meta))
        proc = _labctl("replay", str(bad), "-q")
        assert proc.returncode == 1 and says in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
