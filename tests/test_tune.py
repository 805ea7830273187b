"""labctl tune: the search improves its objective, never returns (or simulates) a candidate the
stability certificate refuses, is reproducible from its seed, writes a profile that loads and
passes ``labctl check``, and without the extra exits 2 with the pip line. Tiny budgets: short runs."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import astuple

import pytest
import yaml

from labctl.errors import LabctlError
from labctl.profile import load_profile, parse_profile
from tests.conftest import profile_dict

pytest.importorskip("optuna")

from labctl.tuning import search
from labctl.tuning.objective import certify
from labctl.tuning.search import TuneSettings, tune
from labctl.tuning.space import Bounds


def short_profile(**gains) -> dict:
    """Experiment 1 cut to 4 s (windows inside it); ``gains`` replace leader_gains fields."""
    data = profile_dict("paper-exp1-adrc")
    data.update(duration_s=4.0, metrics={"windows_s": [[0.0, 4.0], [1.0, 4.0]]})
    data["leader_gains"] = {**data["leader_gains"], **gains}
    return data


SLUGGISH = {"zeta": [2.0, 2.0], "omega": [10.0, 10.0], "wbar": [0.5, 0.5]}
"""A leader far from its best: the search has room to improve it in a few trials."""


def small(**kw) -> TuneSettings:
    return TuneSettings(**{"roles": ("leader",), "trials": 8, "seeds": (1,), "jobs": 1, "sampler_seed": 3,
                           "effort_weight": 0.0, "effort_limit": 10.0, **kw})


def test_search_improves_the_objective_and_returns_only_certified_gains():
    base = parse_profile(short_profile(**SLUGGISH), "sluggish")
    result = tune(base, small())
    assert result.best.score.value < -0.1  # errors down by more than 10 % on the log mean
    assert result.best.verdict.passed and certify(result.tuned).passed
    refused = [t for t in result.trials if not t.verdict.passed]
    assert result.progress.uncertified == len(refused)
    assert all(t.evaluation is None and t.score is None for t in refused)  # never simulated
    assert result.tuned.leader_gains != base.leader_gains and result.tuned.follower_gains == base.follower_gains


def test_refused_candidates_are_never_simulated(monkeypatch):
    simulated = []
    real = search.evaluate_seeds
    monkeypatch.setattr(search, "certify", lambda p: search.Verdict(False, ["refused by the test"]))
    monkeypatch.setattr(search, "evaluate_seeds", lambda data, seeds, pool: simulated.append(data) or real(data, seeds, pool))
    with pytest.raises(LabctlError, match="none of 4 candidates passed the stability certificate"):
        tune(parse_profile(short_profile(), "exp1-short"), small(trials=4))
    assert len(simulated) == 1  # the base gains, for reference; no candidate


def test_same_seed_same_search_whatever_the_workers():
    base = parse_profile(short_profile(**SLUGGISH), "sluggish")
    m12 = Bounds(extended_states=(1, 2))  # 2 trials per m: the base gains, then one sampled
    one = tune(base, small(trials=4, seeds=(1, 2), bounds=m12))
    again = tune(base, small(trials=4, seeds=(1, 2), bounds=m12))
    pooled = tune(base, small(trials=4, seeds=(1, 2), bounds=m12, jobs=2))
    assert [t.params for t in one.trials] == [t.params for t in again.trials] == [t.params for t in pooled.trials]
    for twin in (again, pooled):  # worker processes may round a sum differently in the last ulp
        assert astuple(twin.best.score) == pytest.approx(astuple(one.best.score), rel=1e-12, abs=1e-15)
    other = tune(base, small(trials=4, seeds=(1, 2), bounds=m12, sampler_seed=4))
    assert [t.params for t in other.trials] != [t.params for t in one.trials]


def labctl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "labctl", *args], capture_output=True, text=True, timeout=timeout, check=False)


def test_cli_writes_a_profile_that_loads_and_passes_check(tmp_path):
    src = tmp_path / "exp1-short.yaml"
    src.write_text(yaml.safe_dump({**short_profile(), "name": "exp1-short"}))
    out = tmp_path / "tuned.yaml"
    proc = labctl("tune", str(src), "--trials", "3", "--seeds", "1", "--check-seeds", "1", "--robots", "leader",
                  "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["ok"] and doc["out"] == str(out) and doc["counters"]["done"] == 3
    assert "trial 3/3" in proc.stderr and "effort ratio" in proc.stderr
    text = out.read_text()
    assert text.startswith("# Tuned by `labctl tune` from exp1-short") and "Reproduce: labctl tune" in text
    tuned = load_profile(out)
    assert tuned.name == "exp1-short-tuned" and tuned.duration_s == 4.0
    assert certify(tuned).passed
    check = labctl("check", str(out))
    assert check.returncode == 0, check.stderr


def test_cli_refuses_unknown_robot_pi_and_a_looser_limit():
    proc = labctl("tune", "paper-exp1-adrc", "--robots", "R9", "--trials", "1")
    assert proc.returncode == 2 and "--robots 'R9'" in proc.stderr and "Traceback" not in proc.stderr
    proc = labctl("tune", "paper-exp1-pi", "--trials", "1")
    assert proc.returncode == 2 and "searches ADRC gains" in proc.stderr
    proc = labctl("tune", "paper-exp1-adrc", "--limit", "min_phase_margin_deg=10", "--trials", "1")
    assert proc.returncode == 2 and "looser than the profile's certificate.min_phase_margin_deg = 30" in proc.stderr


@pytest.mark.parametrize("args, expected", [
    (("--limit", "foo=1"), "not a certificate limit (expected one of max_spectral_radius"),
    (("--limit", "min_phase_margin_deg=nan"), "expected KEY=NUMBER"),
    (("--out", "/nonexistent-labctl-dir/tuned.yaml"), "--out /nonexistent-labctl-dir/tuned.yaml: cannot write into"),
    (("--out", "/proc/tuned.yaml"), "cannot write into /proc"),  # root may write any folder's bits, not /proc
])
def test_cli_bad_inputs_are_one_line_before_any_search(args, expected):
    proc = labctl("tune", "paper-exp1-adrc", "--trials", "1", "--seeds", "1", *args)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and expected in lines[0], proc.stderr
    assert "trial" not in proc.stderr  # refused before the first candidate


HIDE_OPTUNA = """
import sys
class Hide:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "optuna":
            raise ModuleNotFoundError(name)
sys.meta_path.insert(0, Hide())
sys.argv = ["labctl", "tune", "paper-exp1-adrc", "--trials", "1"]
from labctl.__main__ import main
main()
"""


def test_without_the_extra_exit_2_with_the_pip_line():
    proc = subprocess.run([sys.executable, "-c", HIDE_OPTUNA], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 2, proc.stderr
    assert "pip install 'labctl[tune]'" in proc.stderr and "Traceback" not in proc.stderr
