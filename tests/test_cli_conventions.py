"""The CLI's conventions (issue 15, point 3), through the real ``labctl`` process: --version,
completion, --json documents, log levels, LABCTL_* defaults, help texts, a required profile for
``run``, "did you mean", progress on stderr, one-line errors, no heavy imports for --help."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import pytest
import yaml

import labctl
from labctl.cli.info import CHECK_KEYS, DRIVERS_KEYS
from labctl.cli.sessions import REPLAY_KEYS, REPORT_KEYS, SESSION_ITEM_KEYS, SESSIONS_KEYS
from labctl.cli.simulate import SIM_KEYS, SIM_SESSION_KEYS
from tests.conftest import PROFILES, profile_dict

BASE_ENV = {k: v for k, v in os.environ.items() if not k.startswith("LABCTL_")}
SHIPPED = sorted(p.stem for p in PROFILES.glob("*.yaml"))


def labctl_(*args, env=None, timeout=120, cwd=None):
    full = {**BASE_ENV, "COLUMNS": "200", "PYTHONUNBUFFERED": "1", **(env or {})}
    return subprocess.run([sys.executable, "-m", "labctl", *args], check=False, capture_output=True, text=True,
                          timeout=timeout, env=full, cwd=cwd)


def one_error_line(proc) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A 1 s simulated session, through ``labctl sim --json``; its document is checked here too."""
    out = tmp_path_factory.mktemp("sessions")
    proc = labctl_("sim", "paper-exp1-adrc", "--duration", "1", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert tuple(doc) == SIM_KEYS and doc["ok"] is True and doc["figures"] is None
    assert tuple(doc["sessions"][0]) == SIM_SESSION_KEYS
    assert "Tracking errors" in proc.stderr  # the table goes to stderr beside a JSON document
    return out, doc["sessions"][0]["session"]


def test_version_flag_and_command():
    for args in (["--version"], ["version"]):
        proc = labctl_(*args)
        assert proc.returncode == 0 and proc.stdout.strip() == labctl.__version__, proc.stderr


def test_completion_script_and_protocol():
    proc = labctl_("--show-completion", "bash")
    assert proc.returncode == 0 and "_labctl_completion" in proc.stdout, proc.stderr
    proc = labctl_(env={"_LABCTL_COMPLETE": "complete_bash", "COMP_WORDS": "labctl re", "COMP_CWORD": "1"})
    assert proc.returncode == 0 and proc.stdout.split() == ["replay", "report"], proc.stderr
    assert "--install-completion" in labctl_("--help").stdout


HELP_COMMANDS = [["sim"], ["run"], ["agent"], ["replay"], ["report"], ["sessions"], ["check"], ["drivers"],
                 ["version"], ["profile", "list"], ["profile", "schema"], ["certs", "issue"]]


@pytest.mark.parametrize("command", HELP_COMMANDS, ids=" ".join)
def test_help_shows_units_examples_and_no_bool_placeholder(command):
    proc = labctl_(*command, "--help")
    assert proc.returncode == 0, proc.stderr
    assert "<bool>" not in proc.stdout
    assert "$ labctl" in proc.stdout or "$ LABCTL_" in proc.stdout  # an example in the epilog
    if command == ["run"]:
        assert "Run for this long [s] instead" in proc.stdout
        assert "LABCTL_SESSIONS" in proc.stdout and "LABCTL_KEEP_CPU_AWAKE" in proc.stdout
    if command == ["certs", "issue"]:
        assert "Validity [days]" in proc.stdout


def test_root_help_documents_the_environment_and_log_options():
    out = labctl_("--help").stdout
    for text in ("LABCTL_SESSIONS", "LABCTL_PROFILE_PATH", "LABCTL_LOG_LEVEL", "--log-level", "--verbose", "--version"):
        assert text in out, text
    assert "<bool>" not in out


def test_run_needs_a_profile_and_lists_the_shipped_ones(tmp_path):
    proc = labctl_("run", cwd=tmp_path)
    assert proc.returncode == 2
    line = one_error_line(proc)
    assert all(name in line for name in SHIPPED), line
    assert not (tmp_path / "sessions").exists()


def test_usage_errors_are_one_line_with_exit_2():
    proc = labctl_("run", "paper-exp1-adrc", "--durat", "3")
    assert proc.returncode == 2 and "--duration" in one_error_line(proc)
    proc = labctl_("simm")
    assert proc.returncode == 2 and "'sim'" in one_error_line(proc)


def test_did_you_mean_profile_name_and_key(tmp_path):
    proc = labctl_("check", "paper-exp1-adrk")
    assert proc.returncode == 2 and "did you mean 'paper-exp1-adrc'?" in one_error_line(proc)
    data = profile_dict("paper-exp1-adrc")
    data["durration_s"] = 3
    data["robots"][1]["folows"] = data["robots"][1].pop("follows")
    path = tmp_path / "typo.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = labctl_("check", str(path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "durration_s = 3: Extra inputs are not permitted; did you mean 'duration_s'?" in proc.stderr
    assert "did you mean 'follows'?" in proc.stderr


def test_did_you_mean_set_key(session):
    _, folder = session
    proc = labctl_("replay", folder, "--set", "leader_gain.wbar=[2,2]")
    assert proc.returncode == 2 and "did you mean 'leader_gains'?" in one_error_line(proc)


def test_json_check_and_drivers():
    doc = json.loads(labctl_("check", "paper-exp2-pi", "--json").stdout)
    assert tuple(doc) == CHECK_KEYS
    assert doc["formation"]["leader"] == doc["formation"]["order"][0] and doc["links"]["R1"] == "sim"
    assert doc["profile"]["name"] == "paper-exp2-pi"
    doc = json.loads(labctl_("drivers", "--json").stdout)
    assert tuple(doc) == DRIVERS_KEYS and "sim" in doc["pose_sources"] and "bluetooth" in doc["robot_links"]


def test_json_replay_verify_and_what_if(session):
    _, folder = session
    proc = labctl_("replay", folder, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert set(doc) == set(REPLAY_KEYS) and doc["identical"] is True and doc["divergence"] is None
    assert "bit for bit" in proc.stderr
    doc = json.loads(labctl_("replay", folder, "--controller", "pi", "--json").stdout)
    assert doc["mode"] == "what-if" and doc["controller"] == "pi" and len(doc["runs"]) == 2


def test_json_sessions_and_labctl_sessions_default(session):
    root, folder = session
    for proc in (labctl_("sessions", str(root), "--json"), labctl_("sessions", "--json", env={"LABCTL_SESSIONS": str(root)})):
        assert proc.returncode == 0, proc.stderr
        doc = json.loads(proc.stdout)
        assert tuple(doc) == SESSIONS_KEYS and tuple(doc["sessions"][0]) == SESSION_ITEM_KEYS
        assert doc["sessions"][0]["path"] == folder and doc["sessions"][0]["state"] == "completed"
    proc = labctl_("sessions", str(root / "nonexistent"), "--json")
    assert proc.returncode == 2 and proc.stdout == "" and "no such sessions folder" in one_error_line(proc)


def test_json_report(session, tmp_path):
    _, folder = session
    proc = labctl_("report", folder, "--out", str(tmp_path / "report"), "--json", timeout=240)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert tuple(doc) == REPORT_KEYS and len(doc["figures"]) == 6
    assert doc["sessions"] == json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert "━" not in proc.stderr.split("Tracking errors")[0]  # no progress bar when stderr is not a terminal


def test_labctl_sessions_and_profile_path_defaults(tmp_path):
    extra = tmp_path / "profiles"
    extra.mkdir()
    data = profile_dict("paper-exp1-pi")
    data["name"] = "my-lab"
    (extra / "my-lab.yaml").write_text(yaml.safe_dump(data))
    env = {"LABCTL_SESSIONS": str(tmp_path / "runs"), "LABCTL_PROFILE_PATH": os.pathsep.join([str(tmp_path / "missing"), str(extra)])}
    assert "my-lab" in labctl_("profile", "list", env=env).stdout
    proc = labctl_("sim", "my-lab", "--duration", "0.2", "-q", env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert [p.name.endswith("my-lab") for p in (tmp_path / "runs").iterdir()] == [True]
    assert not (tmp_path / "sessions").exists()


def test_log_levels_reach_the_labctl_loggers():
    assert "DEBUG labctl.cli: profile 'paper-exp2-pi'" in labctl_("-vv", "check", "paper-exp2-pi").stderr
    assert "DEBUG" in labctl_("check", "paper-exp2-pi", env={"LABCTL_LOG_LEVEL": "debug"}).stderr
    assert "DEBUG" not in labctl_("-q", "check", "paper-exp2-pi", env={"LABCTL_LOG_LEVEL": "debug"}).stderr
    assert "DEBUG" not in labctl_("check", "paper-exp2-pi").stderr


def test_log_level_arithmetic_and_driver_loggers():
    from labctl.cli.conventions import LogLevel, configure_logging, log_level

    assert log_level(LogLevel.warning, 0, False) == logging.WARNING
    assert log_level(LogLevel.warning, 1, False) == logging.INFO
    assert log_level(LogLevel.warning, 5, False) == logging.DEBUG
    assert log_level(LogLevel.debug, 0, True) == logging.ERROR
    driver = logging.getLogger("labctl.drivers.zenoh_bus.link")
    before = logging.getLogger("labctl").level
    try:
        configure_logging(logging.DEBUG)
        assert driver.isEnabledFor(logging.DEBUG)
        configure_logging(logging.ERROR)
        assert not driver.isEnabledFor(logging.WARNING)
    finally:
        logging.getLogger("labctl").setLevel(before)


def test_progress_only_on_a_terminal_and_not_quiet(monkeypatch):
    from labctl.cli import common

    monkeypatch.setattr(logging.getLogger("labctl"), "level", logging.WARNING)
    monkeypatch.setattr(type(common.err_console), "is_terminal", property(lambda self: True))
    assert not common.progress_bar("x", quiet=False).disable
    assert common.progress_bar("x", quiet=True).disable
    monkeypatch.setattr(logging.getLogger("labctl"), "level", logging.ERROR)  # labctl -q
    assert common.progress_bar("x", quiet=False).disable
    monkeypatch.setattr(logging.getLogger("labctl"), "level", logging.WARNING)
    monkeypatch.setattr(type(common.err_console), "is_terminal", property(lambda self: False))
    assert common.progress_bar("x", quiet=False).disable


def test_strict_json_has_no_nan():
    from labctl.cli.conventions import plain

    assert json.dumps(plain({"a": float("nan"), "b": [float("inf"), 1.5], "c": (1, 2)}), allow_nan=False) == \
        '{"a": null, "b": [null, 1.5], "c": [1, 2]}'


def test_cli_package_imports_nothing_heavy():
    code = ("import sys, labctl.cli; heavy = ('numpy', 'scipy', 'matplotlib', 'rerun', 'zenoh', 'pydantic', 'labctl.sim', "
            "'labctl.profile', 'labctl.metrics'); print([m for m in heavy if m in sys.modules])")
    proc = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=60, env=BASE_ENV)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_readme_quick_reference_names_real_commands_and_options():
    import re

    from tests.conftest import REPO

    text = (REPO / "README.md").read_text()
    block = text[text.index("After the first run"):]
    block = block[block.index("```bash"):block.index("```", block.index("```bash") + 3)]
    calls = {call for line in block.splitlines()[1:] for call in re.findall(r"labctl((?: -{1,2}[a-z-]+)*) ([a-z]+)", line.split("#")[0])}
    assert ("", "sessions") in calls and (" -v", "run") in calls
    for root_opts, command in sorted(calls):
        proc = labctl_(*root_opts.split(), command, "--help")
        assert proc.returncode == 0, (root_opts, command, proc.stderr)


def test_report_shows_progress_on_a_terminal(session, tmp_path):
    """stderr on a real pseudo-terminal: the progress bar is drawn there (stdout stays clean)."""
    import pty
    import select

    _, folder = session
    master, slave = pty.openpty()
    env = {**BASE_ENV, "COLUMNS": "120", "TERM": "xterm"}
    proc = subprocess.Popen([sys.executable, "-m", "labctl", "report", folder, "--out", str(tmp_path / "r")],
                            stdout=subprocess.PIPE, stderr=slave, env=env)
    os.close(slave)
    seen = b""
    try:
        while True:  # bounded: ends at EOF of the pty (the process exited) or after 240 s of silence
            ready, _, _ = select.select([master], [], [], 240)
            if not ready:
                break
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not chunk:
                break
            seen += chunk
        out, _ = proc.communicate(timeout=240)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, seen.decode(errors="replace")
    text = seen.decode(errors="replace")
    assert "figures" in text and "━" in text.split("report:")[0]  # the bar, before the closing line
    assert b"Tracking errors" in out
