"""Output paths and Rerun targets that cannot work are one line and exit 2 before any work:
report --out, --rerun save:PATH of run and replay, and a bad port or host of --rerun serve."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from labctl.cli import app
from labctl.session.playback import PlaybackError, parse_target
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from tests.conftest import load


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("sessions") / "s"
    profile = load("paper-exp1-adrc", duration_s=0.5)
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    return folder


def _one_line_exit_2(args: list[str], *named: str) -> str:
    result = CliRunner().invoke(app, args)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and all(n in lines[0] for n in named), result.output
    assert "Traceback" not in result.output and "pydantic" not in result.output
    return lines[0]


def test_report_out_that_cannot_be_written_is_one_line_before_reading(tmp_path, session):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    _one_line_exit_2(["report", str(session), "--out", "/proc/labctl-x", "-q"], "--out", "/proc/labctl-x")
    _one_line_exit_2(["report", str(session), "--out", str(a_file), "-q"], "--out", "is not a folder")
    _one_line_exit_2(["report", str(tmp_path / "no-such-session"), "--out", str(a_file), "-q"], "--out")  # checked first


@pytest.mark.parametrize("command", ["replay", "run"])
def test_rerun_save_that_cannot_be_written_is_one_line_before_any_work(tmp_path, session, command):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    head = ["replay", str(session)] if command == "replay" else ["run", "paper-exp1-adrc", "--virtual", "--duration", "1",
                                                                   "--out", str(tmp_path / "runs")]
    _one_line_exit_2([*head, "--rerun", "save:/proc/labctl-x.rrd"], "--rerun", "/proc/labctl-x.rrd")
    _one_line_exit_2([*head, "--rerun", f"save:{a_file}/x.rrd"], "--rerun", "is not a folder")
    _one_line_exit_2([*head, "--rerun", f"save:{tmp_path}"], "--rerun", "a folder, expected a file")
    assert not (tmp_path / "runs").exists()  # no session was started


def test_replay_saves_into_a_folder_it_makes(tmp_path, session):
    target = tmp_path / "new" / "sub" / "x.rrd"
    result = CliRunner().invoke(app, ["replay", str(session), "--rerun", f"save:{target}", "-q"])
    assert result.exit_code == 0, result.output
    assert target.stat().st_size > 0


@pytest.mark.parametrize("text,named", [
    ("serve:127.0.0.1:99999", "port 99999: Input should be less than or equal to 65535"),
    ("serve:localhost:9876", "host 'localhost' is not an IP address"),
    ("serve:::1:9876", "an IPv6 host goes in brackets, e.g. serve:[::1]:9876"),
    ("spawn:abc", "the port is not a whole number"),
    ("connect:http://x", "expected rerun://"),
])
def test_a_bad_rerun_target_is_one_line_naming_what_is_wrong(session, text, named):
    with pytest.raises(PlaybackError) as caught:
        parse_target(text)
    assert "\n" not in str(caught.value) and named in str(caught.value) and text in str(caught.value)
    _one_line_exit_2(["replay", str(session), "--rerun", text], named)


def test_good_serve_hosts_are_taken():
    assert parse_target("serve:[::1]:9876").host == "[::1]"
    assert parse_target("serve:0.0.0.0:9000").port == 9000
    assert parse_target("serve").host == "127.0.0.1"
