"""The array tick (labctl.core.formation_array, labctl.runtime.safety_array) against the scalar tick:
the same commands (bit for bit or within 1e-12), the same safety events, stops and counters on
random chains and trees with dropouts, stale bodies, jumps, NaN, unknown bodies, counter resets,
link-down, e-stop/clear and extra stops (issue 14 point 1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.formation_array import ArrayFormationController, array_unsupported
from labctl.core.kinematics import Pose
from labctl.runtime.control_tick import ARRAY_MIN_ROBOTS, ControlTick, choose_path
from labctl.runtime.ports import BodyStamp, PoseFrame
from labctl.runtime.pose_gate_array import PoseArray
from labctl.runtime.proximity import close_pairs
from tests.conftest import load
from tests.tick_formations import formation_poses, formation_profile, frame_of

TOL = 1e-12
SAFETY = {"min_distance_m": 0.005, "geofence": {"x": [-4.0, 4.0], "y": [-4.0, 4.0]}, "resume_hold_s": 0.05}


def _close(a, b) -> bool:
    return all(abs(x - y) <= TOL * max(1.0, abs(x)) for x, y in zip(a, b))


def assert_same(scalar, array, k: int) -> None:
    """One tick's outputs agree: commands, controller outputs, events, stops, fresh poses."""
    assert list(scalar.applied) == list(array.applied), k
    for name, u in scalar.applied.items():
        assert _close(u, array.applied[name]), (k, name, u, array.applied[name])
    assert list(scalar.results) == list(array.results), k
    for name, res in scalar.results.items():
        other = array.results[name]
        assert res.output.status == other.output.status, (k, name)
        assert res.saturated == other.saturated, (k, name)
        for a, b in (
            (res.command, other.command), (res.output.u, other.output.u), (res.output.e, other.output.e),
            (res.output.z_hat, other.output.z_hat), (res.output.reference, other.output.reference),
            (res.measurement, other.measurement),
            (res.output.input_matrix[0], other.output.input_matrix[0]),
            (res.output.input_matrix[1], other.output.input_matrix[1]),
        ):
            assert _close(a, b), (k, name, a, b)
    assert scalar.events == array.events, (k, scalar.events, array.events)
    assert dict(scalar.stopped) == dict(array.stopped), k
    assert list(scalar.fresh) == list(array.fresh), k
    assert scalar.ref_time_s == array.ref_time_s
    for name, p in scalar.fresh.items():
        assert tuple(p) == tuple(array.fresh[name]), (k, name)


def run_both(profile, ticks: int, seed: int, controlled=None, leader_chain="full", faults=True, stamps=False, rate=1.0):
    """Feed the same random frames to a scalar and an array tick; compare every tick.

    ``rate`` scales the per-robot fault probabilities (dropouts, stale bodies, jumps, link-down)."""
    a = ControlTick(profile, controlled, leader_chain, path="scalar")
    b = ControlTick(profile, controlled, leader_chain, path="array")
    assert (a.path, b.path) == ("scalar", "array")
    names = list(a.graph.order)
    n = len(names)
    rng = np.random.default_rng(seed)
    xyt = formation_poses(profile, rng)
    h = profile.tick_s
    hidden = np.zeros(n, dtype=bool)
    counters = np.arange(n) * 0 + 1
    for k in range(ticks):
        t = k * h
        xyt = xyt + rng.normal(0.0, 0.0005, xyt.shape)
        link_up = {name: True for name in names}
        extra = None
        if faults:
            hidden ^= rng.random(n) < 0.01 * rate  # bodies that go stale and come back
            drop = hidden | (rng.random(n) < 0.03 * rate)
            sent = xyt.copy()
            jumps = rng.random(n) < 0.01 * rate
            sent[jumps, :2] += 0.5
            if rng.random() < 0.02:
                sent[rng.integers(n), rng.integers(3)] = math.nan
            frame = frame_of(names, sent, k, t, drop)
            if rng.random() < 0.05:
                frame = frame._replace(poses={**frame.poses, "ghost": Pose(0.0, 0.0, 0.0)})
            for name in rng.choice(names, size=max(1, n // 20)):
                link_up[name] = not rng.random() < 0.3 * rate
            if rng.random() < 0.1:
                extra = {str(rng.choice(names)): "not_started"}
            if stamps:
                counters += 1
                counters[rng.random(n) < 0.01] = 0  # restarted senders
                delay = rng.uniform(0.0, 0.03, n)
                frame = frame._replace(
                    stamps={nm: BodyStamp(int(counters[i]), t + 7.0, t + delay[i]) for i, nm in enumerate(names)},
                    capture_time=None,
                )
        else:
            frame = frame_of(names, xyt, k, t)
        if faults and k % 97 == 40:
            for tick in (a, b):
                tick.supervisor.estop(k, t, "test")
        if faults and k % 97 in (50, 55):
            for tick in (a, b):
                tick.supervisor.clear(k, t, "test")
        assert_same(a.run(k, frame, link_up, extra_stops=extra), b.run(k, frame, link_up, extra_stops=extra), k)
    assert a.supervisor.rejection_counts() == b.supervisor.rejection_counts()
    assert dict(a.state) == dict(b.state) or _states_close(a.state, b.state)
    return a, b


def _states_close(sa, sb) -> bool:
    assert sorted(sa) == sorted(sb)  # dict order (first measurement) is not part of the contract
    for name in sa:
        flat_a = np.hstack([np.ravel(np.asarray(x, dtype=float)) for x in sa[name]])
        flat_b = np.hstack([np.ravel(np.asarray(x, dtype=float)) for x in sb[name]])
        assert np.allclose(flat_a, flat_b, rtol=TOL, atol=TOL), name
    return True


@pytest.mark.parametrize("kind", ["chain", "tree"])
@pytest.mark.parametrize("n", [3, 30, 300])
def test_random_formations_same_commands_and_events(kind, n):
    ticks = 110 if n < 300 else 50
    run_both(formation_profile(n, kind, seed=n, safety=SAFETY), ticks=ticks, seed=n)
    run_both(formation_profile(n, kind, seed=n + 1, safety=SAFETY), ticks=ticks + 20, seed=n, rate=0.05)


def test_thousand_robots_without_faults():
    _, b = run_both(formation_profile(1000, "tree", seed=4, safety=SAFETY), ticks=5, seed=4, faults=False)
    assert b.path == "array"


@pytest.mark.parametrize(
    "variant",
    [
        {"controller": "pi"},
        {"follower_gains": {"zeta": [4.0, 4.0], "omega": [30.0, 30.0], "wbar": [1.2, 1.2], "extended_states": 3}},
        {"follower_gains": {"zeta": [4.0, 4.0], "omega": [30.0, 30.0], "wbar": [1.2, 1.2], "saturation_aware": True}},
        {"safety": dict(SAFETY, resume="manual", stop_on_out_of_view=False)},
        {"safety": dict(SAFETY, geofence=None, min_distance_m=0.0)},
    ],
    ids=["pi", "adrc-m3", "saturation-aware", "manual-resume", "no-fence"],
)
def test_law_and_safety_variants(variant):
    run_both(formation_profile(40, "tree", seed=7, **{"safety": SAFETY, **variant}), ticks=100, seed=7)


@pytest.mark.parametrize("controller", ["adrc", "pi"])
def test_reference_step_shifts_the_observer_alike(controller):
    profile = formation_profile(60, "tree", seed=9, controller=controller, alpha_max=0.8, step_s=0.1, safety=SAFETY)
    a, _ = run_both(profile, ticks=50, seed=9, faults=False)
    assert a.run(50, None, {}).ref_time_s > 0.1  # τ went past the step: the shift of ê ran on both paths


def test_per_body_stamps_counter_resets_and_delays():
    run_both(formation_profile(25, "chain", seed=3, safety=SAFETY), ticks=150, seed=3, stamps=True)


def test_agent_subset_with_direct_leader_chain():
    profile = formation_profile(30, "tree", seed=5, safety=SAFETY)
    controlled = [f"R{i}" for i in range(0, 30, 3)]
    run_both(profile, ticks=120, seed=5, controlled=controlled, leader_chain="direct")


@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    n=st.integers(min_value=2, max_value=60),
    kind=st.sampled_from(["chain", "tree"]),
    seed=st.integers(min_value=0, max_value=2**16),
)
def test_property_same_tick(n, kind, seed):
    run_both(formation_profile(n, kind, seed=seed, safety=SAFETY), ticks=40, seed=seed)


def test_paper_profile_stays_scalar_and_array_agrees():
    profile = load("paper-exp1-adrc", duration_s=2.0)
    assert ControlTick(profile).path == "scalar"  # 3 robots: below the crossover
    assert ARRAY_MIN_ROBOTS > 3
    run_both(profile, ticks=200, seed=1, faults=False)


def test_pose_array_frame_is_read_without_conversion():
    profile = formation_profile(50, "chain", seed=2, safety=SAFETY)
    a, b = ControlTick(profile, path="array"), ControlTick(profile, path="array")
    names = list(a.graph.order)
    xyt = formation_poses(profile, np.random.default_rng(2))
    present = np.ones(len(names), dtype=bool)
    present[7] = False
    up = {nm: True for nm in names}
    for k in range(20):
        as_dict = frame_of(names, xyt, k, k * profile.tick_s, ~present)
        as_array = as_dict._replace(poses=PoseArray(names, xyt.copy(), present))
        assert_same(a.run(k, as_dict, up), b.run(k, as_array, up), k)
    assert "R7" not in b.run(20, as_array, up).fresh


def test_auto_path_and_explicit_fallback():
    small, big = formation_profile(3), formation_profile(ARRAY_MIN_ROBOTS)
    assert ControlTick(small).path == "scalar" and ControlTick(big).path == "array"
    assert choose_path("array", 3, None) == "array"
    tick = ControlTick(big, path="scalar")
    law = next(iter(tick.controller.follower_laws.values()))
    law.deadband = 0.01  # an option the array path does not implement
    reason = array_unsupported(tick.controller)
    assert reason is not None and "deadband" in reason
    assert choose_path("auto", 1000, reason) == "scalar" and choose_path("array", 1000, reason) == "scalar"
    with pytest.raises(ValueError, match="no array form"):
        ArrayFormationController(tick.controller)
    with pytest.raises(ValueError, match="tick path"):
        choose_path("fast", 3, None)


def test_state_view_reads_like_the_scalar_state():
    profile = formation_profile(12, "chain")
    tick = ControlTick(profile, path="array")
    names = list(tick.graph.order)
    assert "R1" not in tick.state
    tick.run(0, frame_of(names, formation_poses(profile, np.random.default_rng(0)), 0, 0.0), {n: True for n in names})
    assert "R1" in tick.state and len(tick.state) == 12
    assert len(tick.state["R1"]) == 3  # (channel d, channel α, η*) as FollowerADRC keeps it
    with pytest.raises(ValueError):
        tick.state = {}


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    pts=st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3)), min_size=0, max_size=80),
    d=st.sampled_from([0.0, 0.05, 0.3, 1.0]),
)
def test_grid_pairs_are_the_all_pairs_answer(pts, d):
    x = np.array([p[0] for p in pts], dtype=float)
    y = np.array([p[1] for p in pts], dtype=float)
    a, b = close_pairs(x, y, d)
    got = {tuple(sorted((int(i), int(j)))) for i, j in zip(a, b)}
    want = {
        (i, j)
        for i in range(len(pts))
        for j in range(i + 1, len(pts))
        if abs(x[i] - x[j]) < d and abs(y[i] - y[j]) < d and math.hypot(x[i] - x[j], y[i] - y[j]) < d
    }
    assert got == want and len(a) == len(got)


def test_grid_pairs_far_and_huge_coordinates():
    x = np.array([0.0, 0.01, 1e300, -1e300, 1e300, 5e9])
    y = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 5e9])
    a, b = close_pairs(x, y, 0.1)
    assert {tuple(sorted((int(i), int(j)))) for i, j in zip(a, b)} == {(0, 1), (2, 4)}


def test_pose_array_as_mapping():
    arr = PoseArray(["A", "B"], np.array([[1.0, 2.0, 0.5], [3.0, 4.0, -0.5]]), np.array([True, False]))
    assert list(arr) == ["A"] and len(arr) == 1 and arr["A"] == Pose(1.0, 2.0, 0.5)
    with pytest.raises(KeyError):
        arr["B"]
    frame = PoseFrame(0, 0.0, arr)
    assert dict(frame.poses) == {"A": Pose(1.0, 2.0, 0.5)}


def test_wrap_array_is_wrap_angle_bit_for_bit():
    from labctl.core.formation_array import wrap_array
    from labctl.core.kinematics import wrap_angle

    rng = np.random.default_rng(0)
    special = [math.pi, -math.pi, 0.0, -0.0, 2 * math.pi, 1e300, -1e300, math.nextafter(math.pi, 0.0)]
    for a in (rng.uniform(-20, 20, 20000), rng.uniform(-math.pi, math.pi, 20000), np.array(special + [k * math.pi for k in range(-9, 9)])):
        want = np.array([wrap_angle(float(v)) for v in a])
        got = wrap_array(a)
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))


@pytest.mark.parametrize("controller", ["adrc", "pi"])
def test_a_follower_on_its_leaders_front_point_is_stopped_alike(controller):
    """Coincident front points (d = 0: no bearing α, B_ij undefined) stop the follower with status
    'singular' on both paths, its own followers stop with it, no observer takes a NaN, and the
    formation resumes when the poses part (the scalar law raised ZeroDivisionError; the array one
    commanded 0 with status 'ok' and put NaN into the observer)."""
    profile = formation_profile(4, "chain", seed=3, controller=controller).model_copy(
        update={"safety": formation_profile(4).safety.model_copy(update={"min_distance_m": 0.0})})
    a = ControlTick(profile, None, "full", path="scalar")
    b = ControlTick(profile, None, "full", path="array")
    names = list(a.graph.order)
    xyt = formation_poses(profile, np.random.default_rng(3))
    stops = {}
    for k in range(400):
        w = min(1.0, k / 60, max(0.0, (200 - k) / 60))  # R2 slides onto R1's pose (ticks 60-140), then back
        poses = xyt.copy()
        poses[2] = xyt[1] if w == 1.0 else xyt[2] + w * (xyt[1] - xyt[2])
        outs = [tick.run(k, frame_of(names, poses, k, k * profile.tick_s), dict.fromkeys(names, True)) for tick in (a, b)]
        assert_same(*outs, k)
        if k == 100:
            stops = dict(outs[1].stopped)
            assert outs[1].results[names[2]].output.status == "singular"
    assert "singular" in stops[names[2]] and "leader_stopped" in stops[names[3]] and names[1] not in stops
    for tick in (a, b):
        flat = np.hstack([np.ravel(np.asarray(x, dtype=float)) for s in tick.state.values() for x in s])
        assert np.isfinite(flat).all()
    assert not outs[1].stopped, outs[1].stopped  # apart again: resumed through the rule
