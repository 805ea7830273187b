"""``labctl check`` refuses what ``labctl run`` and ``labctl agent`` refuse (labctl.security), with the same line."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from labctl.cli import app
from labctl.cli.run import security_gate
from labctl.profile import load_profile
from labctl.security import InsecureSetupError

PROFILES = Path(__file__).resolve().parents[1] / "profiles"


def _variant(tmp_path: Path, name: str, old: str, new: str, extra: str = "") -> Path:
    text = (PROFILES / name).read_text()
    assert old in text
    path = tmp_path / f"variant-{name}"
    path.write_text(text.replace(old, new) + extra)
    return path


def _refusal(path: Path, role: str) -> str:
    with pytest.raises(InsecureSetupError) as exc:
        security_gate(load_profile(path), role)
    return str(exc.value)


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_check_refuses_a_profile_run_refuses_with_the_same_line(tmp_path):
    wide = _variant(tmp_path, "zenoh-lab-exp1-adrc.yaml", "tcp/127.0.0.1:7460", "tcp/0.0.0.0:7460")
    result = CliRunner().invoke(app, ["check", str(wide)])
    assert result.exit_code == 2, result.output
    assert _flat(_refusal(wide, "run")) in _flat(result.output)
    assert "Traceback" not in result.output


def test_check_refuses_what_labctl_agent_refuses(tmp_path):
    agents = _variant(tmp_path, "zenoh-agents-exp1-adrc.yaml",
                      'bus: {mode: client, connect: ["tcp/127.0.0.1:7460"]',
                      'bus: {mode: peer, listen: ["tcp/0.0.0.0:0"], connect: ["tcp/127.0.0.1:7460"]')
    assert security_gate(load_profile(agents), "run") is not None  # the supervisor would start
    result = CliRunner().invoke(app, ["check", str(agents)])
    assert result.exit_code == 2, result.output
    assert _flat(_refusal(agents, "agent")) in _flat(result.output)
    json_result = CliRunner().invoke(app, ["check", str(agents), "--json"])
    assert json_result.exit_code == 2


def test_check_passes_loopback_and_accepted_risk_with_the_warning(tmp_path):
    ok = CliRunner().invoke(app, ["check", str(PROFILES / "zenoh-lab-exp1-adrc.yaml")])
    assert ok.exit_code == 0, ok.output
    assert "security (run): 1 listener(s), 0 beyond loopback" in ok.output
    accepted = _variant(tmp_path, "zenoh-lab-exp1-adrc.yaml", "tcp/127.0.0.1:7460", "tcp/0.0.0.0:7460", "insecure: true\n")
    result = CliRunner().invoke(app, ["check", str(accepted)])
    assert result.exit_code == 0, result.output
    assert "WARNING:" in result.output and "insecure: true" in result.output
