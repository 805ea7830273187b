"""The scalar tick's shortcuts give what the rules they skip would give: a formation schedule that
keeps its last segment answers as a search from scratch, and the supervisor's "nothing to stop,
hold or resume" return never passes over a latch, a stop or a hold."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.references import FormationSchedule
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.safety import ESTOP, GEOFENCE
from tests.tick_formations import formation_profile, frame_of, lattice_poses

SAFETY = {"geofence": {"x": [-1000.0, 1000.0], "y": [-1000.0, 1000.0]}}
SPACING = 0.3


def segment_value(segments: list[tuple[float, float, float]], t: float) -> tuple[float, float]:
    """η* at t by the rule itself: the last segment (in time order) started at or before t, else the first."""
    ordered = sorted(segments)
    chosen = ordered[0]
    for seg in ordered:
        if seg[0] <= t:
            chosen = seg
    return chosen[1], chosen[2]


start = st.sampled_from([0.0, 0.5, 1.0, 15.0]) | st.floats(-5.0, 30.0)
times = st.sampled_from([0.0, 0.5, 1.0, 15.0, -1.0, 1e9]) | st.floats(-10.0, 40.0) | st.just(math.nan)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(start, st.floats(0.1, 1.0), st.floats(-3.0, 3.0)), min_size=1, max_size=5),
       st.lists(times, min_size=1, max_size=30))
def test_schedule_keeps_its_segment_and_answers_as_a_search(segments, ts):
    schedule = FormationSchedule(segments)
    for t in ts:  # any order: forwards, backwards, on the borders, before the first start
        got = schedule.reference(t)
        if math.isnan(t):
            assert tuple(got) == tuple(schedule.values[-1])  # a search puts NaN after every start
        else:
            assert tuple(got) == segment_value(segments, t)


def _tick_and_frames(n: int = 3):
    profile = formation_profile(n, "chain", seed=n, d=0.8 * SPACING, alpha_max=0.0, safety=SAFETY)  # every robot moves
    tick = ControlTick(profile, path="scalar")
    names = list(tick.graph.order)
    xyt = lattice_poses(profile, SPACING)
    h = tick.h

    def frame(k: int):
        return frame_of(names, xyt, k, k * h)

    return tick, frame, {name: True for name in names}


def test_an_estop_after_the_last_tick_stops_every_robot_on_the_next():
    tick, frame, link = _tick_and_frames()
    out = tick.run(0, frame(0), link)
    assert not out.stopped and all(cmd != (0.0, 0.0) for cmd in out.applied.values())
    tick.supervisor.estop(0, 0.0, "operator")  # latched between ticks: nobody is stopped yet
    out = tick.run(1, frame(1), link)
    assert all(cmd == (0.0, 0.0) for cmd in out.applied.values())
    assert all(ESTOP in reasons for reasons in out.stopped.values()) and len(out.stopped) == 3


def test_a_latch_without_a_stop_yet_stops_the_robot_and_its_followers():
    tick, frame, link = _tick_and_frames()
    tick.run(0, frame(0), link)
    tick.supervisor.state.latched["R1"].add(GEOFENCE)
    out = tick.run(1, frame(1), link)
    assert out.applied["R0"] != (0.0, 0.0)
    assert out.applied["R1"] == out.applied["R2"] == (0.0, 0.0)
    assert set(out.stopped) == {"R1", "R2"}


def test_robots_hold_after_a_clear_before_they_resume():
    tick, frame, link = _tick_and_frames()
    tick.run(0, frame(0), link)
    tick.supervisor.estop(0, 0.0, "operator")
    tick.run(1, frame(1), link)
    tick.supervisor.clear(1, tick.h, "operator")
    hold_ticks = math.ceil(tick.supervisor.limits.resume_hold_s / tick.h)
    k = 2
    for k in range(2, 2 + hold_ticks):  # no reason any more, but the hold runs: still stopped
        out = tick.run(k, frame(k), link)
        assert all(cmd == (0.0, 0.0) for cmd in out.applied.values()), k
    out = tick.run(k + 1, frame(k + 1), link)
    assert not out.stopped and all(cmd != (0.0, 0.0) for cmd in out.applied.values())
    assert [e.kind for e in out.events].count("resume") == 3
