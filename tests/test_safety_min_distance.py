"""The scalar supervisor's minimum-distance rule (a sweep along x over sorted bodies) names exactly
the robots of the all-pairs rule: |Δx| < d and |Δy| < d and distance < d, for any pair of fresh bodies."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.core.kinematics import Pose
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.safety import MIN_DISTANCE
from tests.tick_formations import formation_profile

SAFETY = {"geofence": {"x": [-1000.0, 1000.0], "y": [-1000.0, 1000.0]}, "min_distance_m": 0.2}
N = 8
SUPERVISOR = ControlTick(formation_profile(N, "tree", seed=1, safety=SAFETY), path="scalar").supervisor
"""One supervisor: ``_conditions`` reads only its arguments and the supervisor's constants."""

coordinate = st.sampled_from([0.0, 0.1, 0.15, 0.2, 0.3, -0.1]) | st.floats(-0.6, 0.6)  # ties and borders


def all_pairs(poses: dict[str, Pose], d: float) -> set[str]:
    out = set()
    items = list(poses.items())
    for i, (a, pa) in enumerate(items):
        for b, pb in items[i + 1 :]:
            if abs(pa.x - pb.x) < d and abs(pa.y - pb.y) < d and math.hypot(pa.x - pb.x, pa.y - pb.y) < d:
                out |= {a, b}
    return out


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate), min_size=0, max_size=N), st.data())
def test_min_distance_is_the_all_pairs_answer(points, data):
    names = data.draw(st.permutations([f"R{i}" for i in range(N)]))  # any order of the fresh mapping
    poses = {name: Pose(x, y, 0.0) for name, (x, y) in zip(names, points)}
    reasons = SUPERVISOR._conditions(poses, {}, {})
    flagged = {name for name, found in reasons.items() if MIN_DISTANCE in found}
    assert flagged == all_pairs(poses, SAFETY["min_distance_m"])
