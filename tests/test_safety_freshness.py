"""Per-body pose freshness, the resume rule, 'followers of a stopped robot stop' and the
reference clock of a stopped leader (issue 10 points 3 and 4), on the pure supervisor."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.kinematics import Pose
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.ports import BodyStamp, PoseFrame
from labctl.runtime.pose_checks import MAX_OFFSET_RISE, PoseGate
from labctl.runtime.safety import LEADER_STOPPED, STALE, STALE_LEADER
from tests.conftest import load

H = 0.005
STALE_S = 0.05
SENDER = 1234.5  # the sender's clock reads daemon time + SENDER [s]


def gate(**kw) -> PoseGate:
    return PoseGate({"R1", "R2", "R3"}, H, STALE_S, 3.0, 30.0, **kw)


def sample(body: str, n: int, t_capture: float, delay: float, pose=None) -> tuple[str, Pose, BodyStamp]:
    """Body's sample number n captured at daemon time t_capture [s], received delay [s] later."""
    pose = pose or Pose(0.01 * n * H, 0.0, 0.0)
    return body, pose, BodyStamp(n, t_capture + SENDER, t_capture + delay)


def frame(*samples) -> PoseFrame:
    poses = {b: p for b, p, _ in samples}
    stamps = {b: s for b, _, s in samples}
    return PoseFrame(0, min(s.receive_time for s in stamps.values()), poses, None, stamps)


def feed(g: PoseGate, samples):
    """One frame of these samples, checked at the newest receive time."""
    return g.ingest(frame(*samples), max(s.receive_time for _, _, s in samples))


def test_each_body_is_checked_on_its_own_stamps():
    g = gate()
    assert set(feed(g, [sample("R1", 10, 0.0, 0.001), sample("R2", 50, 0.0, 0.001)])) == {"R1", "R2"}
    fresh = feed(g, [sample("R1", 11, H, 0.001), sample("R2", 49, 0.0, H + 0.001)])
    assert g.counts == {"R2.counter_not_advancing": 1}
    assert set(fresh) == {"R1", "R2"}  # R2's previous pose is still fresh
    feed(g, [sample("R2", 51, 0.0, H + 0.001)])  # counter advances, capture time does not
    assert g.counts["R2.capture_not_advancing"] == 1


def test_a_sample_older_than_stale_on_the_senders_clock_is_rejected():
    g = gate()
    for n in range(20):
        feed(g, [sample("R1", n, n * H, 0.002)])
    fresh = feed(g, [sample("R1", 20, 20 * H, 1.0)])  # stamps advance, but it is 1 s late
    assert g.counts == {"R1.too_old": 1}
    assert fresh == {}  # the last good pose has aged beyond stale_pose_s by now
    resumed = ["R1" in feed(g, [sample("R1", n, n * H, 0.002)]) for n in (220, 221, 222)]
    assert resumed == [False, False, True]  # stale: back after resume_samples good samples


def test_a_capture_clock_running_ahead_is_rejected():
    g = gate()
    feed(g, [sample("R1", 0, 0.0, 0.001)])
    feed(g, [sample("R1", 1, 1.0, -0.999)])  # capture advanced 1 s, receive only 1 ms
    assert g.counts == {"R1.capture_ahead": 1}


def test_capture_on_the_daemon_clock_is_aged_exactly():
    g = gate()
    old = PoseFrame(1, 10.06, {"R1": Pose(0, 0, 0)}, 10.0, None, True)
    assert g.ingest(old, 10.06) == {}
    assert g.counts == {"R1.too_old": 1}
    assert "R1" in g.ingest(PoseFrame(2, 10.1, {"R1": Pose(0, 0, 0)}, 10.09, None, True), 10.1)


def test_a_replayed_old_track_after_a_stale_period_is_never_used():
    """R1 live 0-1.5 s at 200 Hz, silent 0.5 s, then its samples of 0.5-1.5 s replayed as recorded."""
    g = gate()
    sent = []
    for n in range(300):
        s = sample("R1", n, n * H, 0.001, Pose(0.1 * n * H, 0.0, 0.0))
        sent.append(s)
        assert "R1" in feed(g, [s])
    used_old = 0
    for i in range(200):
        now = 2.0 + i * H
        _, pose, stamp = sent[100 + i]
        used_old += "R1" in g.ingest(frame(("R1", pose, BodyStamp(stamp.counter, stamp.capture_time, now))), now)
    assert used_old == 0
    assert g.counts == {"R1.counter_not_advancing": 200}


def test_a_delay_line_after_a_stale_period_is_never_used():
    """Samples captured 1 s before they arrive, counters and capture times continuing."""
    g = gate()
    for n in range(300):
        feed(g, [sample("R1", n, n * H, 0.001)])
    used = 0
    for i in range(400):  # at 2.0 + i·h the sample captured 1 s earlier
        n = 200 + i
        used += "R1" in feed(g, [sample("R1", n, n * H, 1.0)])
    assert used == 0
    assert g.counts["R1.counter_not_advancing"] == 100  # captured 1.0-1.5 s: already seen
    assert g.counts["R1.too_old"] == 300  # captured 1.5-3.0 s: new, but 1 s old


def test_a_stale_body_resumes_only_after_consecutive_good_samples():
    g = gate(resume_samples=3)
    for n in range(10):
        feed(g, [sample("R1", n, n * H, 0.001)])
    base = 100
    far = Pose(1.0, 0.0, 0.0)  # moved 1 m while occluded: no jump check against the old pose
    results = []
    for i in range(6):
        n = base + i
        pose = far if i % 2 == 0 else Pose(-1.0, 0.0, 0.0)  # alternating: every other one jumps
        results.append("R1" in feed(g, [sample("R1", n, n * H, 0.001, pose)]))
    assert not any(results)
    assert g.counts["R1.pose_jump"] == 3  # each jump restarts the streak without a reference
    results = [("R1" in feed(g, [sample("R1", n, n * H, 0.001, far)])) for n in range(200, 204)]
    assert results == [False, False, True, True]


def test_the_offset_minimum_follows_clock_drift_but_not_a_creeping_delay():
    g = gate()
    drift = 2e-4  # the sender's clock loses 200 µs per second against the daemon's
    for n in range(60 * 200):
        t = n * H
        name, pose, stamp = sample("R1", n, t, 0.001)
        stamp = BodyStamp(n, t * (1.0 - drift) + SENDER, t + 0.001)
        g.ingest(frame((name, pose, stamp)), t + 0.001)
    assert g.counts == {}
    g2 = gate()
    rejected_at = None
    for n in range(60 * 200):  # the delay grows by 2 ms per second
        t = n * H
        if "R1" not in feed(g2, [sample("R1", n, t, 0.001 + 2e-3 * t)]) and rejected_at is None:
            rejected_at = t
    limit = STALE_S / (2e-3 - MAX_OFFSET_RISE)
    assert rejected_at is not None and rejected_at <= limit + 6.0  # + one window of the filter


def test_a_flood_of_implausible_samples_keeps_the_robot_stopped_and_is_counted():
    tick = ControlTick(load("paper-exp1-adrc", duration_s=3.0))
    poses = dict(tick.profile.initial_poses())
    link_up = {n: True for n in poses}
    for k in range(40):
        tick.run(k, PoseFrame(k, k * H, poses, k * H), link_up)
    bad = 0
    for k in range(40, 240):  # R2: NaN, a counter going back, a capture time 1 s old, in turn
        flood = dict(poses)
        stamp = BodyStamp(10_000 + k, k * H - 1.0, k * H) if k % 3 == 2 else BodyStamp(5, k * H, k * H)
        if k % 3 == 0:
            flood["R2"] = Pose(math.nan, 0.0, 0.0)
        out = tick.run(k, PoseFrame(k, k * H, flood, k * H, {"R2": stamp}), link_up)
        bad += 1
        if k > 60:
            assert out.applied["R2"] == (0.0, 0.0) and out.applied["R1"] == (0.0, 0.0)
            assert "R2" not in out.fresh
    counts = tick.supervisor.rejection_counts()
    assert sum(v for key, v in counts.items() if key.startswith("R2.")) == bad
    assert counts["R2.non_finite"] == len([k for k in range(40, 240) if k % 3 == 0])
    assert tick.supervisor.fault_counts() == counts


# -- followers of a stopped robot stop -----------------------------------------------------
def _tick(**overrides) -> ControlTick:
    return ControlTick(load("paper-exp1-adrc", duration_s=3.0, **overrides))


def _frame(tick, k):
    return PoseFrame(k, k * H, dict(tick.profile.initial_poses()), k * H)


@pytest.mark.parametrize("cause", ["link", "extra"])
def test_a_stopped_leader_stops_its_whole_chain_and_all_resume_together(cause):
    tick = _tick()  # R3 leads, R2 follows R3, R1 follows R2
    resumed = {}
    for k in range(400):
        link_up = {"R1": True, "R2": True, "R3": True}
        extra = None
        if 100 <= k < 200:
            if cause == "link":
                link_up["R2"] = False
            else:
                extra = {"R2": "experiment paused"}
        out = tick.run(k, _frame(tick, k), link_up, extra_stops=extra)
        if k == 150:
            assert out.applied["R2"] == (0.0, 0.0) and out.applied["R1"] == (0.0, 0.0)
            assert LEADER_STOPPED in out.stopped["R1"]
            assert out.applied["R3"] != (0.0, 0.0)
        for e in out.events:
            if e.kind == "resume":
                resumed[e.robot] = e.tick
    hold = round(tick.profile.safety.resume_hold_s / H)
    assert resumed == {"R2": 200 + hold, "R1": 200 + hold}


def test_an_agent_with_a_direct_chain_stops_on_its_leaders_reported_stop():
    profile = load("paper-exp1-adrc", duration_s=3.0)
    tick = ControlTick(profile, ["R1"], "direct")
    link_up = {"R1": True}
    for k in range(60):
        extra = {"R1": LEADER_STOPPED} if k >= 50 else None
        out = tick.run(k, _frame(tick, k), link_up, extra_stops=extra)
    assert out.applied["R1"] == (0.0, 0.0) and out.stopped["R1"] == frozenset({LEADER_STOPPED})


def test_a_stale_leader_pose_stops_the_chain_below_it():
    tick = _tick()
    link_up = {"R1": True, "R2": True, "R3": True}
    for k in range(200):
        f = _frame(tick, k)
        if k >= 100:
            f = f._replace(poses={n: p for n, p in f.poses.items() if n != "R3"})
        out = tick.run(k, f, link_up)
    assert STALE in out.stopped["R3"]
    assert {STALE_LEADER, LEADER_STOPPED} <= out.stopped["R2"] and LEADER_STOPPED in out.stopped["R1"]


# -- the reference clock of a stopped leader -----------------------------------------------
def test_the_reference_clock_pauses_while_the_leader_is_stopped_and_equals_t_otherwise():
    tick = _tick()
    link_up = {"R1": True, "R2": True, "R3": True}
    taus = {}
    for k in range(500):
        if k == 100:
            tick.supervisor.estop(k, k * H, "test")
        if k == 200:
            tick.supervisor.clear(k, k * H, "test")
        taus[k] = tick.run(k, _frame(tick, k), link_up).ref_time_s
    hold = round(tick.profile.safety.resume_hold_s / H)
    assert all(taus[k] == k * H for k in range(101))
    assert all(taus[k] == 100 * H for k in range(101, 200 + hold + 1))
    assert taus[499] == pytest.approx((499 - (100 + hold)) * H, abs=1e-12)


def test_the_formation_waits_for_a_stopped_follower():
    tick = _tick()
    taus = []
    for k in range(300):
        link_up = {"R1": True, "R2": not 100 <= k < 150, "R3": True}
        out = tick.run(k, _frame(tick, k), link_up)
        taus.append(out.ref_time_s)
        if k == 120:
            assert out.applied["R3"] != (0.0, 0.0)  # the leader is not stopped: its reference waits
    hold = round(tick.profile.safety.resume_hold_s / H)
    assert taus[100] == taus[150 + hold] == 100 * H
    assert taus[299] == pytest.approx((299 - (50 + hold)) * H, abs=1e-12)


def test_missed_ticks_advance_the_reference_clock_by_the_ticks_that_passed():
    tick = _tick()
    link_up = {"R1": True, "R2": True, "R3": True}
    for k in (0, 1, 2, 5, 6):
        out = tick.run(k, _frame(tick, k), link_up)
        assert out.ref_time_s == k * H


# -- property: nothing older than stale_pose_s is ever used --------------------------------
LATENCY = 0.001
STEP_M = 1e-4  # the body moves 0.1 mm per sample (2 cm/s): sample c is at x = c·STEP_M

_phase = st.one_of(
    st.tuples(st.just("fresh"), st.integers(1, 40), st.just(0)),  # the sender's newest sample
    st.tuples(st.just("silent"), st.integers(1, 200), st.just(0)),  # nothing arrives
    st.tuples(st.just("late"), st.integers(1, 40), st.integers(2, 400)),  # the sample of d ticks ago
)


@settings(max_examples=200, deadline=None)
@given(st.lists(_phase, min_size=1, max_size=25))
def test_no_pose_older_than_stale_is_ever_fresh(phases):
    """A sender captures sample c at c·h (its counter c, its own clock); per tick the link
    delivers its newest sample, nothing, or the one of d ticks ago (a replay or a delay line)."""
    g = gate()
    k = 0

    def tick(c: int | None) -> None:
        nonlocal k
        now = k * H + LATENCY
        f = None
        if c is not None and c >= 0:
            pose = Pose(c * STEP_M, 0.0, 0.0)
            f = PoseFrame(0, now, {"R1": pose}, None, {"R1": BodyStamp(c, c * H + SENDER, now)})
        fresh = g.ingest(f, now)
        if "R1" in fresh:
            captured = round(fresh["R1"].x / STEP_M) * H
            assert now - captured <= STALE_S + LATENCY + MAX_OFFSET_RISE * now + 1e-9
        k += 1

    tick(0)
    for kind, n, d in phases:
        for _ in range(n):
            tick(None if kind == "silent" else k - d)


def test_a_restarted_sender_resumes_from_scratch_but_its_old_samples_stay_out():
    g = gate(resume_samples=3)
    for n in range(500, 520):
        feed(g, [sample("R1", n, (n - 500) * H, 0.001)])
    t = 20 * H
    used = ["R1" in feed(g, [sample("R1", n, t + n * H, 0.001)]) for n in range(4)]  # counter from 0
    assert used == [False, False, True, True]
    assert g.counts == {"R1.counter_reset": 1}
    old = sample("R1", 510, 10 * H, 0.001)  # a sample of the first run, replayed
    assert feed(g, [old]).get("R1") != old[1]
    assert g.counts["R1.capture_not_advancing"] == 1
