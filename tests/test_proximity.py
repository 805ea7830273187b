"""The array supervisor's neighbour list over ticks: bodies that appear, vanish and move give
the all-pairs answer over the valid ones on every call, and bodies never seen (their
placeholders all at the origin) are never paired, so a 1000-robot lab whose bodies come into
view one by one keeps a small list."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.runtime.proximity import NeighbourList


def _all_pairs(x, y, valid, d):
    idx = np.flatnonzero(valid)
    return {(int(i), int(j)) for k, i in enumerate(idx) for j in idx[k + 1:]
            if abs(x[i] - x[j]) < d and abs(y[i] - y[j]) < d and math.hypot(x[i] - x[j], y[i] - y[j]) < d}


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 40), st.integers(0, 2**32 - 1))
def test_the_list_gives_the_all_pairs_answer_tick_after_tick(n, seed):
    rng = np.random.default_rng(seed)
    d = 0.3
    x, y = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
    seen = np.zeros(n, dtype=bool)
    near = NeighbourList(d)
    for _ in range(60):
        seen |= rng.random(n) < 0.1  # bodies come into view over time
        valid = seen & (rng.random(n) < 0.9)  # and drop out now and then
        x, y = x + rng.normal(0, 0.05, n), y + rng.normal(0, 0.05, n)
        px, py = np.where(seen, x, 0.0), np.where(seen, y, 0.0)  # never seen: the gate's placeholder (0, 0)
        a, b = near.pairs(px, py, valid)
        assert {tuple(sorted((int(i), int(j)))) for i, j in zip(a, b)} == _all_pairs(px, py, valid, d)


def test_bodies_never_seen_are_not_listed():
    n = 1000
    x, y = np.zeros(n), np.zeros(n)
    valid = np.zeros(n, dtype=bool)
    valid[:100] = True
    x[:100] = np.arange(100) * 0.5  # a line of 100 robots 0.5 m apart; 900 placeholders at the origin
    near = NeighbourList(0.3)
    a, _ = near.pairs(x, y, valid)
    assert len(a) == 0 and len(near._a) < 200  # all pairs of the placeholders would be 404 550
    valid[100] = True
    x[100] = 100.0  # one more comes into view: the list is rebuilt to include it
    near.pairs(x, y, valid)
    assert near.rebuilds == 2 and len(near._a) < 200
