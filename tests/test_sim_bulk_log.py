"""``labctl sim``'s session log in bulk (issue 14.6): blocks of regular ticks go to the recorder as
rows gathered from the run log's, and the log holds the very messages the tick-by-tick packing
writes — on a plain run, on one whose safety events make some blocks irregular, and on one whose
run log spills its rows in the middle of blocks."""

from __future__ import annotations

import pytest

from labctl.runlog import RunLogBuilder
from labctl.session.mcap_scan import scan_messages
from labctl.session.recorder import SessionRecorder
from labctl.sim import log_rows
from labctl.sim.experiment import SimulatedLab
from tests.conftest import load


def _log(folder, profile, bulk: bool, in_process: bool) -> tuple[list, int, SessionRecorder]:
    recorder = SessionRecorder(folder, profile, "sim", chunked=True, in_process=in_process)
    handed = []
    consume_rows = recorder.consume_rows
    recorder.consume_rows = lambda *a: (handed.append(a[-1]), consume_rows(*a))  # type: ignore[method-assign]
    lab = SimulatedLab(profile, recorder, bulk=bulk)
    for k in range(profile.n_ticks()):
        lab.step(k)
    lab.flush()
    recorder.finalize(exit_code=0, reason="test")
    messages = [(t, bytes(d)) for t, _, d in scan_messages((folder / "log.mcap").read_bytes())]
    return messages, sum(handed), recorder


CASES = {
    "plain": {"duration_s": 1.5},
    "safety events": {"duration_s": 3.0, "safety": {"min_distance_m": 0.245}},
}


@pytest.mark.parametrize("in_process", [True, False])
@pytest.mark.parametrize("case", list(CASES))
def test_the_bulk_log_holds_the_messages_of_the_tick_by_tick_one(tmp_path, monkeypatch, case, in_process):
    from labctl.session import recorder as rec

    monkeypatch.setattr(rec.time, "time_ns", lambda: 1_700_000_000_000_000_000)  # the same log times in both
    profile = load("paper-exp1-adrc", **CASES[case])
    ticks, _, by_tick = _log(tmp_path / "ticks", profile, bulk=False, in_process=in_process)
    bulk, in_bulk, by_bulk = _log(tmp_path / "bulk", profile, bulk=True, in_process=in_process)
    assert bulk == ticks and len(bulk) > 900
    assert by_bulk.meta["ticks"] == by_tick.meta["ticks"] == profile.n_ticks()
    assert (by_bulk.frames, by_bulk.first_tick, by_bulk.last_tick) == (by_tick.frames, by_tick.first_tick, by_tick.last_tick)
    if case == "plain":
        assert in_bulk == profile.n_ticks()
    else:  # the blocks with a safety event went tick by tick, the others in bulk
        assert 0 < in_bulk < profile.n_ticks()


def test_a_run_log_that_spills_inside_blocks_gives_the_same_log(tmp_path, monkeypatch):
    from labctl.session import recorder as rec

    monkeypatch.setattr(rec.time, "time_ns", lambda: 1_700_000_000_000_000_000)
    monkeypatch.setattr(RunLogBuilder, "SPILL_BYTES", 450 * 3 * RunLogBuilder.WIDTH * 8)  # every 450 ticks
    profile = load("paper-exp1-adrc", duration_s=3.0)
    ticks, _, _ = _log(tmp_path / "ticks", profile, bulk=False, in_process=True)
    bulk, in_bulk, _ = _log(tmp_path / "bulk", profile, bulk=True, in_process=True)
    assert bulk == ticks
    assert 0 < in_bulk < profile.n_ticks()  # blocks across a spill went tick by tick


def test_the_run_log_and_the_session_log_code_statuses_alike():
    assert log_rows.SAME_CODES
