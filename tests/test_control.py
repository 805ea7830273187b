"""Control laws (eqs. 14, 16, 24, 27), the PI baseline and wheel saturation."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.control import (
    STATUS_OK,
    STATUS_OUT_OF_VIEW,
    STATUS_SINGULAR,
    FollowerADRC,
    FollowerPI,
    LeaderADRC,
    LeaderPI,
    WheelGeometry,
    pi_gains,
    saturate_wheels,
)
from labctl.core.kinematics import PairMeasurement, Pose, leader_matrix, matvec2, pair_input_matrix

H, L = 0.005, 0.1
WHEELS = WheelGeometry(0.045, 0.25, 30.0)


@given(st.floats(-5, 5), st.floats(-30, 30))
def test_saturation_keeps_direction_and_limits_wheels(v, w):
    (vs, ws), scaled = saturate_wheels((v, w), WHEELS)
    wr, wl = WHEELS.to_wheels(vs, ws)
    assert max(abs(wr), abs(wl)) <= WHEELS.wheel_speed_max * (1 + 1e-12)
    assert vs * w == pytest.approx(ws * v, abs=1e-9)  # parallel to (v, ω)
    assert vs * v >= 0 and ws * w >= 0  # same sense
    if not scaled:
        assert (vs, ws) == (v, w)


def test_non_finite_command_becomes_stop():
    assert saturate_wheels((math.nan, 0.0), WHEELS) == ((0.0, 0.0), True)


@settings(max_examples=200, deadline=None)
@given(st.floats(0.15, 1.0), st.floats(-1.4, 1.4), st.floats(-0.1, 0.1), st.floats(-0.3, 0.3),
       st.floats(-1, 1), st.floats(-1, 1))
def test_follower_law_solves_eq14(d, alpha, e_d, e_a, z0, z1):
    law = FollowerADRC(L, H)
    eta = PairMeasurement(d, alpha)
    ref = PairMeasurement(d - e_d, alpha - e_a)
    state = ((0.0, z0), (0.0, z1), None)
    out = law.compute(state, eta, ref)
    assert out.status in (STATUS_OK, STATUS_OUT_OF_VIEW)
    bu = matvec2(pair_input_matrix(eta, L), out.u)
    assert bu[0] == pytest.approx(law.k[0] * out.e[0] + z0, abs=1e-9)
    assert bu[1] == pytest.approx(law.k[1] * out.e[1] + z1, abs=1e-9)
    assert law.k == pytest.approx((1.44, 1.44))  # eq. (16) with W̄ = 1.2


@given(st.floats(-3, 3), st.floats(-3, 3), st.floats(-4, 4), st.floats(-1, 1), st.floats(-1, 1))
def test_leader_law_solves_eq24(x, y, theta, z0, z1):
    law = LeaderADRC(L, H)
    out = law.compute(((0.0, z0), (0.0, z1)), Pose(x, y, theta), (0.3, -0.2))
    au = matvec2(leader_matrix(theta, L), out.u)
    assert au[0] == pytest.approx(-(law.k[0] * out.e[0] + z0), abs=1e-9)
    assert au[1] == pytest.approx(-(law.k[1] * out.e[1] + z1), abs=1e-9)


def test_singular_configuration_is_guarded():
    d = 0.25
    alpha = math.acos(-L / d)
    for law in (FollowerADRC(L, H), FollowerPI(L, H)):
        state = law.initial_state((0.0, 0.0), (0.25, 1.0))
        out = law.compute(state, PairMeasurement(d, alpha), PairMeasurement(0.25, 1.0))
        assert out.status == STATUS_SINGULAR
        assert out.u == (0.0, 0.0)
        assert all(math.isfinite(v) for v in out.e + out.z_hat)


def test_pi_gain_rule_of_section_4_1():
    kp, ki = pi_gains((1.2, 1.2))
    w_pi = 1.2**2 / 2
    assert kp == pytest.approx((2 * w_pi,) * 2) and ki == pytest.approx((w_pi**2,) * 2)


@pytest.mark.parametrize("law_cls", [FollowerADRC, FollowerPI])
def test_follower_closed_loop_on_eq9_with_constant_disturbance(law_cls):
    """ė = −B u + Φ (eq. 9) with Φ constant: both laws drive e to zero; ADRC estimates Φ."""
    law = law_cls(L, H)
    ref = PairMeasurement(0.25, math.pi / 4)
    eta = PairMeasurement(0.32, 0.5)
    phi = (0.03, -0.05)
    state = law.initial_state((eta.d - ref.d, eta.alpha - ref.alpha), (ref.d, ref.alpha))
    for _ in range(int(15 / H)):
        out = law.compute(state, eta, ref)
        u, _ = saturate_wheels(out.u, WHEELS)
        state = law.update(state, out, u)
        bu = matvec2(pair_input_matrix(eta, L), u)
        eta = PairMeasurement(eta.d + H * (-bu[0] + phi[0]), eta.alpha + H * (-bu[1] + phi[1]))
    assert abs(eta.d - ref.d) < 1e-4 and abs(eta.alpha - ref.alpha) < 1e-4
    if law_cls is FollowerADRC:
        assert out.z_hat == pytest.approx(phi, abs=1e-4)


def test_leader_pi_and_adrc_track_a_circle_and_adrc_is_tighter():
    from labctl.core.references import Circle

    circle = Circle(radius=0.5, period=30.0)
    errors = {}
    for law in (LeaderADRC(L, H), LeaderPI(L, H)):
        pose = Pose(0.5 - L, -0.05, math.pi / 2)
        from labctl.core.control import leader_error

        state = law.initial_state(leader_error(pose, circle.point(0.0), L))
        worst = 0.0
        for k in range(int(30 / H)):
            out = law.compute(state, pose, circle.point(k * H))
            u, _ = saturate_wheels(out.u, WHEELS)
            state = law.update(state, out, u)
            pose = Pose(pose.x + H * u[0] * math.cos(pose.theta), pose.y + H * u[0] * math.sin(pose.theta), pose.theta + H * u[1])
            if k * H > 10:
                worst = max(worst, math.hypot(*out.e))
        errors[type(law).__name__] = worst
    assert errors["LeaderADRC"] < 0.01
    assert errors["LeaderADRC"] < errors["LeaderPI"]
