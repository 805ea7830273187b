"""The fast paths of simulation and replay give what the plain paths give, bit for bit.

The run log of an array tick is copied array by array (no result object per robot); the array
plant's frames are PoseArrays; a session names the tick path it was recorded on and replay
runs that path again.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from labctl.formations import FormationRequest, generate_profile
from labctl.profile import parse_profile
from labctl.runlog import RunLog, RunLogBuilder
from labctl.runtime.pose_gate_array import PoseArray
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.session.replay import verify
from labctl.sim.experiment import SimulatedLab, simulate


def _profile(shape: str, n: int, duration_s: float = 0.5, seed: int = 3):
    return parse_profile(generate_profile(FormationRequest(shape, n, duration_s=duration_s, seed=seed)))


def _assert_same(a: RunLog, b: RunLog) -> None:
    for key in RunLog.ARRAYS:
        x, y = getattr(a, key), getattr(b, key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        np.testing.assert_array_equal(x, y, err_msg=key)


@pytest.mark.parametrize("shape, n", [("chain", 40), ("tree", 45)])
def test_array_tick_run_log_rows_equal_the_per_robot_rows(shape, n):
    lab = SimulatedLab(_profile(shape, n))
    assert lab.tick.path == "array" and isinstance(lab.world.frame(0).poses, PoseArray)
    lab = SimulatedLab(_profile(shape, n))
    plain = RunLogBuilder(lab.names, dict(lab.tick.graph.leader_of), lab.profile.controller, lab.h)
    for k in range(lab.profile.n_ticks()):
        frame = lab.world.frame(k)
        out = lab.tick.run(k, frame, lab.link_up)
        lab.world.apply(out.applied)
        truth, rows = lab.world.truth_rows, lab.world.disturbance_rows()
        lab.log.record(out, frame.poses, truth, rows)
        plain._record_scalar(out, dict(frame.poses), lab.world.last_truth, lab.world.disturbances())
    _assert_same(lab.log.build(), plain.build())


def test_array_frames_simulate_as_the_dict_frames(monkeypatch):
    profile = _profile("grid", 42)
    fast = simulate(profile)
    monkeypatch.setattr("labctl.sim.world.SimWorld.frame", _dict_frame)
    _assert_same(fast, simulate(profile))


def _dict_frame(self, k, receive_time=None):
    from labctl.runtime.ports import PoseFrame

    while self.ticks_done < k:
        self.plant.apply_array(self._rows)
        self.plant.advance()
        self.ticks_done += 1
    self._truth, self._measured = self.plant.observe()
    return PoseFrame(k, k * self.h, self._measured, capture_time=k * self.h)


@pytest.mark.parametrize("path", ["scalar", "array"])
def test_a_session_replays_on_the_tick_path_it_was_recorded_on(tmp_path, path):
    profile = _profile("chain", 40, duration_s=0.3)
    folder = tmp_path / path
    recorder = SessionRecorder(folder, profile, "sim")
    simulate(profile, recorder=recorder, path=path)
    recorder.finalize(exit_code=0, reason="test")
    assert json.loads((folder / "session.json").read_text())["tick_path"] == path
    result = verify(read_session(folder))
    assert result.identical and result.ticks == profile.n_ticks()


def test_a_session_naming_an_unknown_tick_path_is_damaged(tmp_path):
    from labctl.session.files import SessionDamaged

    profile = _profile("chain", 3, duration_s=0.1)
    recorder = SessionRecorder(tmp_path / "s", profile, "sim")
    simulate(profile, recorder=recorder)
    recorder.finalize(exit_code=0, reason="test")
    meta = json.loads((tmp_path / "s" / "session.json").read_text())
    (tmp_path / "s" / "session.json").write_text(json.dumps({**meta, "tick_path": "gpu"}))
    with pytest.raises(SessionDamaged, match="tick_path"):
        read_session(tmp_path / "s")


class _Collect:
    """Stands in for the recorder: keeps the samples the simulation hands over."""

    def __init__(self) -> None:
        self.samples: list = []

    def consume(self, samples, dropped) -> None:
        self.samples += samples

    def write_truth(self, *args) -> None:
        pass


def test_an_array_tick_packs_the_same_row_as_its_per_robot_objects():
    from array import array

    from labctl.session.packing import layout_of, pack_tick

    sink = _Collect()
    lab = SimulatedLab(_profile("tree", 41, duration_s=0.2), sink)  # type: ignore[arg-type]
    for k in range(lab.profile.n_ticks()):
        lab.step(k)
    lab.flush()
    assert lab.tick.path == "array" and sink.samples
    for s in sink.samples:
        out = s.out
        plain = s._replace(frame=s.frame._replace(poses=dict(s.frame.poses.items())),
                           out=out._replace(results=dict(out.results.items()), applied=dict(out.applied.items())))
        fast_row, plain_row = array("d"), array("d")
        assert pack_tick(fast_row, s, layout_of(s, None)) and pack_tick(plain_row, plain, layout_of(plain, None))
        assert fast_row.tobytes() == plain_row.tobytes()


@pytest.mark.parametrize("u, wrong", [([1.0, None], False), ([1, 2.0], False), ([1.0], True), ([1.0, "x"], True),
                                      ([True, 0.0], True), ([1.0, 2.0, 3.0], True), (None, True)])
def test_the_record_check_finds_a_malformed_vector(u, wrong):
    from labctl.session.format import TOPIC_FRAME, TOPIC_TICK
    from labctl.session.reader import _malformed

    robot = {"u": u, "e": [0.0, 0.0], "z_hat": [0.0, 0.0], "meas": [0.0, 0.0], "ref": [0.0, 0.0], "status": "ok", "sat": False}
    tick = {"tick": 1, "t": 0.0, "now": 0.0, "link_up": {}, "applied": {}, "robots": {"R1": robot}}
    assert bool(_malformed(TOPIC_TICK, tick)) is wrong
    frame = {"tick": 1, "frame_number": 1, "receive_time": 0.0, "capture_time": None,
             "poses": {"R0": [0.0, 0.0, 0.0], "R1": u + [0.0] if isinstance(u, list) else u}}
    assert bool(_malformed(TOPIC_FRAME, frame)) is wrong
