"""The daemon with mock drivers on the virtual clock: lifecycle, safety, determinism."""

from __future__ import annotations

import asyncio
import os
import signal

import numpy as np

from labctl.core.kinematics import Pose
from labctl.drivers.mock import RecordingLink, ScriptedPoseSource
from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import EXIT_FAULT, EXIT_OK, EXIT_PREFLIGHT, EXIT_SIGTERM, Daemon
from labctl.sim.experiment import simulate
from tests.conftest import load

H = 0.005


def _profile(**overrides):
    overrides.setdefault("duration_s", 3.0)
    return load("paper-exp1-adrc", **overrides)


def _run(profile, script, links=None, hooks=None, **source_kwargs):
    """Run the daemon on a virtual clock; ``hooks[k](daemon, clock)`` run at the start of tick k."""
    clock = VirtualClock()
    source = ScriptedPoseSource(script, clock, **source_kwargs)
    links = links or {name: RecordingLink(name) for name in profile.graph().order}
    daemon = Daemon(profile, clock, source, links)
    if hooks:
        original = source.on_tick

        def on_tick(k):
            if k in hooks:
                hooks[k](daemon, clock)
            original(k)

        source.on_tick = on_tick
        daemon._hooks[0] = on_tick
    outcome = asyncio.run(daemon.run())
    return outcome, links, daemon


def _static(profile):
    poses = profile.initial_poses()
    return lambda k: poses


def _moving(link: RecordingLink, k: int) -> bool:
    cmd = next((c for c in link.commands if c.tick == k), None)
    return cmd is not None and not cmd.stop


def _assert_all_stopped_at_end(links):
    for link in links.values():
        assert link.commands[-1].stop or link.stops, link.robot
        assert link.stops and link.stops[-1].stop
        assert link.closed_with_stop


def test_duration_completes_and_every_link_gets_a_final_stop():
    profile = _profile()
    outcome, links, _ = _run(profile, _static(profile))
    assert outcome.exit_code == EXIT_OK
    assert outcome.stats.ticks == 600 and outcome.stats.missed == 0
    assert all(_moving(link, 10) for link in links.values())
    _assert_all_stopped_at_end(links)


def test_sigterm_stops_every_robot():
    profile = _profile()
    outcome, links, _ = _run(profile, _static(profile), hooks={100: lambda d, c: os.kill(os.getpid(), signal.SIGTERM)})
    assert outcome.exit_code == EXIT_SIGTERM
    assert "SIGTERM" in outcome.reason
    assert outcome.stats.ticks < 200
    _assert_all_stopped_at_end(links)
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL


def test_exception_in_tick_stops_every_robot():
    profile = _profile()

    def script(k):
        if k == 50:
            raise RuntimeError("mocap exploded")
        return profile.initial_poses()

    outcome, links, _ = _run(profile, script)
    assert outcome.exit_code == EXIT_FAULT
    assert "mocap exploded" in outcome.reason
    _assert_all_stopped_at_end(links)


def test_stale_body_stops_robot_and_followers_then_resumes_after_hold():
    profile = _profile()
    poses = profile.initial_poses()
    script = lambda k: {n: p for n, p in poses.items() if not (n == "R2" and 100 <= k < 200)}  # noqa: E731
    outcome, links, daemon = _run(profile, script)
    stale_ms = profile.safety.stale_pose_s
    first_stale_tick = 100 + int(round(stale_ms / H)) + 1
    for k in (first_stale_tick + 5, 190):
        assert not _moving(links["R2"], k) and not _moving(links["R1"], k)
        assert _moving(links["R3"], k)
    hold = int(round(profile.safety.resume_hold_s / H))
    assert not _moving(links["R2"], 200 + hold - 2)
    assert _moving(links["R2"], 200 + hold + 2) and _moving(links["R1"], 200 + hold + 2)
    kinds = [(e.kind, e.robot) for e in outcome.events]
    assert ("stop", "R2") in kinds and ("stop", "R1") in kinds and ("resume", "R2") in kinds
    stop_r1 = next(e for e in outcome.events if e.kind == "stop" and e.robot == "R1")
    assert "stale_leader" in stop_r1.reason


def test_manual_resume_keeps_robot_stopped_until_cleared():
    profile = _profile(safety={"resume": "manual"})
    poses = profile.initial_poses()
    script = lambda k: {n: p for n, p in poses.items() if not (n == "R2" and 100 <= k < 150)}  # noqa: E731
    outcome, links, _ = _run(profile, script, hooks={400: lambda d, c: d.clear_estop("operator")})
    assert not _moving(links["R2"], 390)
    assert _moving(links["R2"], 400 + int(round(profile.safety.resume_hold_s / H)) + 2)


def test_estop_latches_until_cleared():
    profile = _profile()
    outcome, links, _ = _run(
        profile,
        _static(profile),
        hooks={50: lambda d, c: d.estop("test"), 300: lambda d, c: d.clear_estop("test")},
    )
    for k in (51, 150, 299):
        assert all(not _moving(link, k) for link in links.values())
    resume = 300 + int(round(profile.safety.resume_hold_s / H)) + 2
    assert all(_moving(link, resume) for link in links.values())
    assert [e.kind for e in outcome.events if e.kind in ("estop", "clear")] == ["estop", "clear"]


def test_geofence_triggers_and_latches():
    profile = _profile()
    poses = profile.initial_poses()

    def script(k):
        out = dict(poses)
        if k >= 110:  # R3 walks out of the fence (-x) at 2 m/s: fast, but not a jump
            x = max(poses["R3"].x - 0.01 * (k - 110), -2.7)
            out["R3"] = Pose(x, poses["R3"].y, poses["R3"].theta)
        return out

    outcome, links, _ = _run(profile, script)
    assert not _moving(links["R3"], 599)
    stop = next(e for e in outcome.events if e.kind == "stop" and e.robot == "R3")
    assert "geofence" in stop.reason


def test_minimum_distance_triggers():
    profile = _profile()
    poses = dict(profile.initial_poses())
    r3 = poses["R3"]
    poses["R2"] = Pose(r3.x + 0.05, r3.y, r3.theta)
    outcome, links, _ = _run(profile, lambda k: poses)
    assert not _moving(links["R2"], 10) and not _moving(links["R3"], 10)
    assert any(e.kind == "stop" and "min_distance" in e.reason for e in outcome.events)


def test_link_failure_stops_that_robot():
    profile = _profile()
    links = {n: RecordingLink(n, fail_from_tick=100 if n == "R1" else None) for n in profile.graph().order}
    outcome, links, _ = _run(profile, _static(profile), links=links)
    assert _moving(links["R1"], 99) and not _moving(links["R1"], 101)
    assert _moving(links["R3"], 101)
    assert any(e.kind == "stop" and e.robot == "R1" and "link_down" in e.reason for e in outcome.events)


def test_late_tick_is_counted_and_not_repeated():
    profile = _profile()
    outcome, links, _ = _run(profile, _static(profile), hooks={100: lambda d, c: c.advance(2.5 * H)})
    ticks = [c.tick for c in links["R3"].commands if c.tick >= 0]
    assert outcome.stats.missed == 2
    assert len(ticks[:-1]) == len(set(ticks[:-1]))  # the final close-stop repeats the last tick index only
    assert 101 not in ticks and 102 not in ticks and 103 in ticks


def test_bad_frames_are_rejected_counted_and_never_crash():
    profile = _profile()
    poses = dict(profile.initial_poses())
    script = lambda k: {**poses, "wand": Pose(0, 0, 0)} if k == 30 else poses  # noqa: E731
    outcome, links, _ = _run(profile, script, nan_ticks={20: "R2", 21: "R2"}, backwards_ticks={40})
    assert outcome.exit_code == EXIT_OK
    counts = outcome.rejections
    assert counts["R2.non_finite"] == 2
    assert counts["unknown_body"] == 1
    assert all(counts[f"{r}.counter_not_advancing"] == 1 for r in ("R1", "R2", "R3"))
    reports = [e for e in outcome.events if e.kind == "reject"]
    assert len(reports) == len({e.reason for e in reports})  # once per cause


def test_preflight_names_what_is_missing_and_moves_nothing():
    profile = _profile(drivers={"preflight_timeout_s": 0.1})
    poses = {n: p for n, p in profile.initial_poses().items() if n != "R2"}
    outcome, links, _ = _run(profile, lambda k: poses)
    assert outcome.exit_code == EXIT_PREFLIGHT
    assert "R2" in outcome.reason and "not tracked" in outcome.reason
    assert all(not any(not c.stop for c in link.commands) for link in links.values())


def test_link_that_cannot_open_fails_preflight():
    profile = _profile()
    links = {n: RecordingLink(n, open_error="no such port /dev/rfcomm9" if n == "R2" else None) for n in profile.graph().order}
    outcome, links, _ = _run(profile, _static(profile), links=links)
    assert outcome.exit_code == EXIT_PREFLIGHT
    assert "/dev/rfcomm9" in outcome.reason


def test_virtual_clock_run_is_bit_identical_to_labctl_sim():
    profile = _profile(duration_s=5.0)
    clock = VirtualClock()
    source, links, _ = build_drivers(profile, clock)
    outcome = asyncio.run(Daemon(profile, clock, source, links, install_signal_handlers=False).run())
    reference = simulate(profile)
    assert outcome.exit_code == EXIT_OK
    assert outcome.log.command.shape == reference.command.shape
    assert outcome.log.command.tobytes() == reference.command.tobytes()
    assert np.array_equal(outcome.log.z_hat, reference.z_hat, equal_nan=True)
