"""Eq. (2), (3), (6) and Proposition 1."""

from __future__ import annotations

import math

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from labctl.core.kinematics import (
    PairMeasurement,
    Pose,
    front_point,
    is_near_singular,
    leader_in_view,
    leader_matrix,
    matvec2,
    pair_determinant,
    pair_disturbance,
    pair_input_matrix,
    pair_input_matrix_leader,
    pair_measurement,
    wrap_angle,
)

coord = st.floats(-3.0, 3.0)
heading = st.floats(-4.0, 4.0)
speed = st.floats(-1.0, 1.0)
turn = st.floats(-3.0, 3.0)
slip = st.floats(-0.2, 0.2)


def _move(pose: Pose, v: float, w: float, phi: tuple[float, float], dt: float) -> Pose:
    """Eq. (1) advanced by dt with constant ξ̇ (first order is enough for a central difference)."""
    return Pose(
        pose.x + (v * math.cos(pose.theta) + phi[0]) * dt,
        pose.y + (v * math.sin(pose.theta) + phi[1]) * dt,
        pose.theta + w * dt,
    )


@settings(max_examples=300, deadline=None)
@given(coord, coord, heading, coord, coord, heading, speed, turn, speed, turn, slip, slip, slip, slip,
       st.floats(0.02, 0.3))
def test_eq6_matches_finite_differences_of_eq3(xi, yi, ti, xj, yj, tj, vi, wi, vj, wj, pxi, pyi, pxj, pyj, l):
    follower, leader = Pose(xi, yi, ti), Pose(xj, yj, tj)
    eta = pair_measurement(follower, leader, l)
    assume(eta.d > 0.2)
    dt = 1e-6
    ahead = pair_measurement(_move(follower, vi, wi, (pxi, pyi), dt), _move(leader, vj, wj, (pxj, pyj), dt), l)
    behind = pair_measurement(_move(follower, vi, wi, (pxi, pyi), -dt), _move(leader, vj, wj, (pxj, pyj), -dt), l)
    numeric = ((ahead.d - behind.d) / (2 * dt), wrap_angle(ahead.alpha - behind.alpha) / (2 * dt))
    a_u = matvec2(pair_input_matrix_leader(ti, tj, eta, l), (vj, wj))
    b_u = matvec2(pair_input_matrix(eta, l), (vi, wi))
    phi = pair_disturbance(ti, eta, (pxi, pyi), (pxj, pyj))
    model = (a_u[0] - b_u[0] + phi[0], a_u[1] - b_u[1] + phi[1])
    scale = 1.0 + abs(numeric[0]) + abs(numeric[1])
    assert model[0] == pytest.approx(numeric[0], abs=1e-5 * scale)
    assert model[1] == pytest.approx(numeric[1], abs=1e-5 * scale)


@settings(max_examples=200, deadline=None)
@given(coord, coord, heading, speed, turn, st.floats(0.02, 0.3))
def test_eq2_front_point_velocity(x, y, theta, v, w, l):
    pose = Pose(x, y, theta)
    dt = 1e-6
    a = front_point(_move(pose, v, w, (0, 0), dt), l)
    b = front_point(_move(pose, v, w, (0, 0), -dt), l)
    model = matvec2(leader_matrix(theta, l), (v, w))
    assert model[0] == pytest.approx((a[0] - b[0]) / (2 * dt), abs=1e-5)
    assert model[1] == pytest.approx((a[1] - b[1]) / (2 * dt), abs=1e-5)


@given(st.floats(-50, 50))
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -math.pi <= w < math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)


@given(st.floats(0.05, 2.0), st.floats(-math.pi, math.pi), st.floats(0.01, 0.3))
def test_determinant_of_b_is_proposition_1(d, alpha, l):
    eta = PairMeasurement(d, alpha)
    (a, b), (c, e) = pair_input_matrix(eta, l)
    assert a * e - b * c == pytest.approx(pair_determinant(eta, l), abs=1e-9)
    assert pair_determinant(eta, l) == pytest.approx(-(l / d + math.cos(alpha)))


def test_singular_configuration_detected():
    l, d = 0.1, 0.25
    alpha_singular = math.acos(-l / d)
    assert is_near_singular(PairMeasurement(d, alpha_singular), l, 0.05)
    assert is_near_singular(PairMeasurement(d, -alpha_singular), l, 0.05)
    assert not is_near_singular(PairMeasurement(d, math.pi / 2), l, 0.05)
    assert not leader_in_view(alpha_singular)
    assert leader_in_view(math.pi / 4)


def test_alpha_definition_matches_figure_1():
    # Follower at the origin heading +y; leader's front point straight to its right (+x):
    # α = θ_i − atan2(d_y, d_x) = π/2 − 0 = π/2.
    l = 0.1
    follower = Pose(0.0, -l, math.pi / 2)
    leader = Pose(0.25, -l, math.pi / 2)
    eta = pair_measurement(follower, leader, l)
    assert eta.d == pytest.approx(0.25)
    assert eta.alpha == pytest.approx(math.pi / 2)
