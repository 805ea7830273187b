"""Whole-run checks of the paper's experiments against tolerances, and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labctl.metrics import profile_metrics
from labctl.sim.experiment import simulate
from tests.conftest import load


def _rms(metrics, robot, signal, window="20-30s"):
    rm = next(m for m in metrics if m.robot == robot)
    return next(s for s in rm.signals if s.signal == signal).rms[window]


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name in ("paper-exp1-adrc", "paper-exp1-pi", "paper-exp2-adrc", "paper-exp2-pi"):
        profile = load(name)
        log = simulate(profile)
        out[name] = (profile, log, profile_metrics(log, profile))
    return out


@pytest.mark.parametrize("name", ["paper-exp1-adrc", "paper-exp2-adrc"])
def test_adrc_converges_and_stays_bounded(runs, name):
    _, log, metrics = runs[name]
    assert np.all(np.isfinite(log.error))
    assert np.all(np.isfinite(log.z_hat))
    assert _rms(metrics, "R3", "position") < 0.012
    for follower in ("R2", "R1"):
        assert _rms(metrics, follower, "distance") < 0.005
        assert _rms(metrics, follower, "angle") < 0.03
        assert _rms(metrics, follower, "angle", "5-15s") < 0.03


@pytest.mark.parametrize("exp", ["exp1", "exp2"])
def test_adrc_beats_pi(runs, exp):
    adrc = runs[f"paper-{exp}-adrc"][2]
    pi = runs[f"paper-{exp}-pi"][2]
    for window in ("5-15s", "20-30s"):
        assert _rms(adrc, "R3", "position", window) < _rms(pi, "R3", "position", window)
        for follower in ("R2", "R1"):
            assert _rms(adrc, follower, "distance", window) < _rms(pi, follower, "distance", window)
            assert _rms(adrc, follower, "angle", window) < _rms(pi, follower, "angle", window)


def test_slope_hurts_pi_more_than_adrc(runs):
    def cost(name):
        m = runs[name][2]
        return _rms(m, "R3", "position", "0-30s") + sum(_rms(m, f, "distance", "0-30s") for f in ("R1", "R2"))

    adrc_loss = cost("paper-exp2-adrc") - cost("paper-exp1-adrc")
    pi_loss = cost("paper-exp2-pi") - cost("paper-exp1-pi")
    assert pi_loss > 0
    assert pi_loss > 2 * adrc_loss


def test_leader_disturbance_estimate_tracks_total_disturbance(runs):
    """Φ_n = φ_n − χ̇* (eq. 19): after convergence the GPIO's ẑ follows it."""
    profile, log, _ = runs["paper-exp1-adrc"]
    traj = profile.trajectory()
    h = profile.tick_s
    i = log.index("R3")
    sel = log.t > 5.0
    t = log.t[sel]
    ref_rate = np.array([[(a - b) / (2e-4) for a, b in zip(traj.point(x + 1e-4), traj.point(x - 1e-4))] for x in t])
    # φ acts on the body; χ̇* dominates Φ_n. Compare with a generous tolerance (lag of the slow pole).
    total = log.disturbance[sel, i, :] - ref_rate
    err = np.abs(log.z_hat[sel, i, :] - total)
    assert np.median(err) < 0.02
    assert h == 0.005


def test_same_seed_gives_bit_identical_commands():
    a = simulate(load("paper-exp1-adrc", duration_s=3.0))
    b = simulate(load("paper-exp1-adrc", duration_s=3.0))
    assert a.command.tobytes() == b.command.tobytes()
    c = simulate(load("paper-exp1-adrc", duration_s=3.0, seed=99))
    assert a.command.tobytes() != c.command.tobytes()


def test_heading_crossing_pi_causes_no_jump():
    """Every robot's heading sweeps past ±π; errors and estimates stay smooth through the wrap."""
    profile = load("paper-exp1-adrc", duration_s=14.0)
    data = profile.model_dump(mode="json")
    data["plant"].update(position_noise_m=0.0, heading_noise_rad=0.0)
    from labctl.profile import parse_profile

    log = simulate(parse_profile(data))
    wraps = np.abs(np.diff(log.pose_measured[:, :, 2], axis=0)) > math.pi
    assert wraps.any(axis=0).all()  # the wrap really happens for all three robots
    late = log.t[1:] > 2.0
    for series in (log.error, log.z_hat):
        steps = np.abs(np.diff(series, axis=0))[late]
        assert np.all(np.isfinite(steps))
        assert steps.max() < 0.01


def test_follower_uses_only_d_and_alpha():
    """A follower computes from (d, α) alone: with an onboard measurement and no poses of it or its
    leader, its command equals the one computed from poses giving the same η."""
    from labctl.build import build_formation_controller
    from labctl.core.kinematics import pair_measurement

    profile = load("paper-exp1-adrc")
    fc = build_formation_controller(profile)
    poses = profile.initial_poses()
    eta = pair_measurement(poses["R1"], poses["R2"], profile.geometry.front_point_l)
    _, from_poses = fc.compute({}, 1.0, {"R1": poses["R1"], "R2": poses["R2"]})
    _, from_sensor = fc.compute({}, 1.0, {}, pair_measurements={"R1": eta})
    assert set(from_sensor) == {"R1"}
    assert from_sensor["R1"].command == from_poses["R1"].command
    assert from_sensor["R1"].output.e == from_poses["R1"].output.e
