"""The out-of-view rule: one function (kinematics.leader_in_view), one margin (safety.out_of_view_margin_rad)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from labctl.cli.common import resolve_profile
from labctl.core.control import STATUS_OUT_OF_VIEW, FollowerADRC
from labctl.core.kinematics import VIEW_MARGIN_RAD, PairMeasurement, leader_in_view
from labctl.profile import parse_profile
from labctl.sim.experiment import simulate


@settings(max_examples=200, deadline=None)
@given(alpha=st.floats(-3 * math.pi, 3 * math.pi), margin=st.floats(0.0, 1.0))
def test_the_controller_status_and_the_rule_agree(alpha, margin):
    law = FollowerADRC(0.1, 0.005, view_margin_rad=margin)
    state = law.initial_state((0.0, 0.0), (0.25, math.pi / 2))
    out = law.compute(state[:2], PairMeasurement(0.6, alpha), PairMeasurement(0.25, math.pi / 2))
    if out.status != "singular":
        assert (out.status == STATUS_OUT_OF_VIEW) == (not leader_in_view(alpha, margin))


def test_rule_is_symmetric_and_wraps():
    edge = math.pi / 2 + VIEW_MARGIN_RAD
    assert leader_in_view(edge - 1e-9) and leader_in_view(-(edge - 1e-9))
    assert not leader_in_view(edge + 1e-9) and not leader_in_view(-(edge + 1e-9))
    assert leader_in_view(2 * math.pi + 0.3)
    assert not leader_in_view(math.pi)


def _noisy(name: str, margin: float, seed: int):
    data = resolve_profile(name).model_dump()
    data["plant"]["position_noise_m"] *= 4
    data["plant"]["heading_noise_rad"] *= 4
    data["seed"] = seed
    data["duration_s"] = 4.0
    data["safety"]["out_of_view_margin_rad"] = margin
    return parse_profile(data)


@pytest.mark.parametrize("seed", [1, 3])
def test_four_times_the_noise_makes_no_spurious_stop_at_the_start(seed):
    """α* = π/2 at the start: R1 peaks ~0.10 rad past π/2 with 4x noise, which the old 0.1 rad
    margin called out of view; the default margin leaves it in view."""
    old = simulate(_noisy("paper-exp1-adrc", 0.1, seed))
    new = simulate(_noisy("paper-exp1-adrc", VIEW_MARGIN_RAD, seed))
    stops = lambda log: [e for e in log.meta["events"] if e["reason"] == STATUS_OUT_OF_VIEW]  # noqa: E731
    peak = float(np.max(np.abs(new.measurement[:, new.names.index("R1"), 1])) - math.pi / 2)
    assert 0.1 < peak < VIEW_MARGIN_RAD / 2
    assert stops(old), "the old 0.1 rad margin stops R1 at the start"
    assert stops(new) == [] and new.meta["events"] == []
