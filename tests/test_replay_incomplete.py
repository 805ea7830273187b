"""A replay of a cut log verifies only its readable part: the summary says where the log is cut
and why, and the exit code (5) tells it from a complete verification (0) and a divergence (1)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from labctl.session.format import TOPIC_TICK
from labctl.session.recorder import SessionRecorder
from labctl.sim.experiment import simulate
from tests.conftest import load

ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _replay(*args):
    return subprocess.run([sys.executable, "-m", "labctl", "replay", *args], capture_output=True, text=True, timeout=120, env=ENV, check=False)


def test_a_cut_log_reproduces_its_readable_part_and_exits_5(tmp_path):
    profile = load("paper-exp1-adrc", duration_s=1.0)
    folder = tmp_path / "cut"
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder._put(TOPIC_TICK, 200, 1.0, {"tick": 200, "t": 1.0, "now": 1.0, "link_up": {}, "applied": {"R1": "fast"}, "robots": {}})
    recorder.finalize(exit_code=0, reason="test")
    meta = json.loads((folder / "session.json").read_text())
    meta["ticks"] = 400  # as if the recorder had written 400 ticks and the log lost the rest
    (folder / "session.json").write_text(json.dumps(meta))
    proc = _replay(str(folder), "-q")
    assert proc.returncode == 5, proc.stderr
    (summary,) = [line for line in proc.stderr.splitlines() if line.startswith("replay reproduces")]
    assert summary.startswith("replay reproduces all 600 commands of the 200 readable ticks bit for bit")
    assert "; the log is cut after tick 199 (200 of the 400 recorded ticks readable; /labctl/tick record after tick 199: malformed" in summary
    assert summary.endswith("an incomplete verification, exit 5")
    doc = json.loads(_replay(str(folder), "--json").stdout)
    assert doc["truncated"] is True and doc["identical"] is True


def test_a_whole_log_still_exits_0_and_help_names_the_codes(tmp_path):
    profile = load("paper-exp1-adrc", duration_s=0.5)
    folder = tmp_path / "whole"
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    proc = _replay(str(folder), "-q")
    assert proc.returncode == 0, proc.stderr
    assert "replay reproduces all 300 commands of 100 ticks bit for bit" in proc.stderr and "cut" not in proc.stderr
    help_text = " ".join(_replay("--help").stdout.split())
    assert "5 the log is cut" in help_text and "0 every recorded command reproduced" in help_text
