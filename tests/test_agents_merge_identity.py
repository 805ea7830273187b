"""labctl merge: an agent session from another run of the same profile is refused (the run's
tick 0, recorded by the supervisor and by each agent, must agree); sessions recorded before
the field existed still merge."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest

from labctl.session.agents_merge import MergeError, _agent_records


def _session(kind: str, start_unix: float | None, **meta):
    data = {"kind": kind, **meta, **({} if start_unix is None else {"start_unix": start_unix})}
    ticks = [{"tick": k, "applied": {"R3": [0.1, 0.0]}} for k in range(3)]
    return SimpleNamespace(meta=data, profile=SimpleNamespace(name="exp1"), path=Path(f"/s/{kind}"), ticks=ticks)


def test_an_agent_of_another_run_is_refused_and_the_same_run_merges():
    supervisor = _session("run", 1.8e9, agents=["R3"])
    with pytest.raises(MergeError, match=r"agent of another run of 'exp1' \(its tick 0 at Unix time 1800000060.000"):
        _agent_records([_session("agent", 1.8e9 + 60, controlled=["R3"])], supervisor)
    assert set(_agent_records([_session("agent", 1.8e9, controlled=["R3"])], supervisor)) == {"R3"}
    assert set(_agent_records([_session("agent", None, controlled=["R3"])], supervisor)) == {"R3"}  # older session
