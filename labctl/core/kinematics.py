"""Kinematics of the front point and of a leader/follower pair (paper section 2-3.1).

Frames and units: world frame, x and y in metres, headings in radians measured from
the world x axis, counter-clockwise positive. Velocities: v [m/s] along the heading,
ω [rad/s] counter-clockwise. The front point χ sits l [m] ahead of the wheel-axle
midpoint.

All functions are pure and work on Python floats (fast per robot); they accept numpy
scalars too. Matrices are returned as row-major tuples ``((a, b), (c, d))``.
"""

from __future__ import annotations

import math
from typing import NamedTuple


TWO_PI = 2.0 * math.pi

Matrix2 = tuple[tuple[float, float], tuple[float, float]]
Vector2 = tuple[float, float]


def wrap_angle(angle: float) -> float:
    """Wrap an angle [rad] to [-π, π)."""
    return (angle + math.pi) % TWO_PI - math.pi


class Pose(NamedTuple):
    """A planar pose: position [m; world frame], heading θ [rad; world frame]."""

    x: float
    y: float
    theta: float


class PairMeasurement(NamedTuple):
    """η_ij = (d_ij, α_ij) of eq. (3): distance [m] and formation angle [rad, wrapped to [-π, π)]."""

    d: float
    alpha: float


def front_point(pose: Pose, l: float) -> Vector2:
    """Front point χ_i = (x + l cos θ, y + l sin θ) [m; world frame] (section 2.1)."""
    return (pose.x + l * math.cos(pose.theta), pose.y + l * math.sin(pose.theta))


def leader_matrix(theta: float, l: float) -> Matrix2:
    """Decoupling matrix A_i(θ, l) of eq. (2): χ̇ = A u + φ, with det A = l."""
    c, s = math.cos(theta), math.sin(theta)
    return ((c, -l * s), (s, l * c))


def pair_measurement(follower: Pose, leader: Pose, l: float) -> PairMeasurement:
    """η_ij of eq. (3) from the follower's (i) and its leader's (j) poses.

    d_ij = |χ_j − χ_i| and α_ij = θ_i − atan2(d_y, d_x), wrapped to [-π, π).
    """
    chi_i = front_point(follower, l)
    chi_j = front_point(leader, l)
    dx = chi_j[0] - chi_i[0]
    dy = chi_j[1] - chi_i[1]
    return PairMeasurement(math.hypot(dx, dy), wrap_angle(follower.theta - math.atan2(dy, dx)))


def pair_input_matrix_leader(theta_i: float, theta_j: float, eta: PairMeasurement, l: float) -> Matrix2:
    """A_ij(θ_i, θ_j, η_ij) of eq. (6): how the leader's input u_j moves η_ij."""
    beta = eta.alpha - theta_i + theta_j
    c, s = math.cos(beta), math.sin(beta)
    return ((c, -l * s), (-s / eta.d, -(l / eta.d) * c))


def pair_input_matrix(eta: PairMeasurement, l: float) -> Matrix2:
    """B_ij(η_ij) of eq. (6): η̇ = A_ij u_j − B_ij u_i + φ_ij. Depends on (d, α) only."""
    c, s = math.cos(eta.alpha), math.sin(eta.alpha)
    return ((c, -l * s), (-s / eta.d, -(1.0 + (l / eta.d) * c)))


def pair_disturbance(theta_i: float, eta: PairMeasurement, phi_i: Vector2, phi_j: Vector2) -> Vector2:
    """φ_ij of eq. (6): the pair's share of the slip disturbances φ_i, φ_j [m/s; world frame]."""
    gamma = theta_i - eta.alpha
    c, s = math.cos(gamma), math.sin(gamma)
    dphx = phi_j[0] - phi_i[0]
    dphy = phi_j[1] - phi_i[1]
    return (c * dphx + s * dphy, (s * dphx - c * dphy) / eta.d)


def pair_determinant(eta: PairMeasurement, l: float) -> float:
    """det B_ij = −(l/d + cos α) (Proposition 1)."""
    return -(l / eta.d + math.cos(eta.alpha))


VIEW_MARGIN_RAD = 0.25
"""Default margin [rad] of the out-of-view rule past the paper's α* = π/2 (see ``leader_in_view``)."""


def leader_in_view(alpha: float, margin_rad: float = VIEW_MARGIN_RAD) -> bool:
    """The out-of-view rule: the leader is in view while |α| ≤ π/2 + margin [rad].

    The set (7) of Proposition 1 is cos α < 0 (the leader behind the follower's axis); the
    paper's own α* = π/2 sits on its border, so the rule allows ``margin_rad`` past it for the
    transients and measurement noise around α* = π/2 (|α| − π/2 peaks at 0.08–0.10 rad with
    0.5–2 mm noise in the paper's experiments). The default 0.25 rad stays below the near-singular
    band of the paper's formations (|l/d + cos α| < 0.05 begins at π/2 + 0.36 rad for l = 0.1 m,
    d = 0.25 m), so a leader that drifts behind is named out of view before B_ij degenerates.
    """
    return abs((alpha + math.pi) % TWO_PI - math.pi) <= 0.5 * math.pi + margin_rad  # |wrap_angle(α)|, inline: every follower, every tick


def is_near_singular(eta: PairMeasurement, l: float, margin: float) -> bool:
    """True when |det B_ij| < margin, i.e. cos α is within ``margin`` of −l/d (Proposition 1)."""
    return abs(pair_determinant(eta, l)) < margin


def matvec2(m: Matrix2, u: Vector2) -> Vector2:
    """m u for a 2×2 matrix."""
    return (m[0][0] * u[0] + m[0][1] * u[1], m[1][0] * u[0] + m[1][1] * u[1])
