"""The run log reads the array tick's fresh poses as arrays: the same rows as through the
mapping (a Pose per robot), NaN where a robot had no fresh pose, for random masks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.runlog import _pose_rows
from labctl.runtime.tick_views import FreshPoses


@settings(max_examples=50, deadline=None)
@given(st.integers(1, 60), st.integers(0, 2**32 - 1))
def test_fresh_poses_give_the_rows_of_their_mapping(n, seed):
    rng = np.random.default_rng(seed)
    names = [f"R{i}" for i in range(n)]
    x, y, theta = rng.normal(size=(3, n))
    mask = rng.random(n) < 0.7
    fresh = FreshPoses(names, {name: i for i, name in enumerate(names)}, mask, x, y, theta, rng.permutation(n))
    fast = _pose_rows(names, fresh)
    slow = _pose_rows(names, dict(fresh))
    np.testing.assert_array_equal(fast, slow)
    assert np.isnan(fast[~mask]).all() and np.isfinite(fast[mask]).all()
