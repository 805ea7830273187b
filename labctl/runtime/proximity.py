"""Pairs of bodies closer than a distance, with a uniform grid instead of all pairs.

Pure numpy, O(N + candidates): cell size = the distance d [m], so two bodies closer than d
lie in the same or adjacent cells. Bodies are sorted by cell key (column-major); each body
looks only at its own column's cells (its own and the next row up) and the next column's
three cells, so every candidate pair is visited once. The test on a candidate is the
scalar supervisor's, in its order: |Δx| < d and |Δy| < d and hypot(Δx, Δy) < d.
"""

from __future__ import annotations

import numpy as np

_MAX_CELL = 2**30
"""Cell indices are clipped to ±2³⁰: far-away bodies share edge cells (still checked exactly)."""


def close_pairs(x: np.ndarray, y: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b), a ≠ b, of points closer than d [m] (each unordered pair once)."""
    n = len(x)
    empty = np.zeros(0, dtype=np.intp)
    if n < 2 or not d > 0.0:
        return empty, empty
    ix = np.clip(np.floor(x / d), -_MAX_CELL, _MAX_CELL).astype(np.int64)
    iy = np.clip(np.floor(y / d), -_MAX_CELL, _MAX_CELL).astype(np.int64)
    stride = np.int64(2 * _MAX_CELL + 4)
    key = ix * stride + iy
    order = np.argsort(key, kind="stable")
    skey = key[order]
    pos = np.arange(n)
    # own column: cells (ix, iy) and (ix, iy + 1), bodies after this one in sort order
    lo_own = pos + 1
    hi_own = np.searchsorted(skey, skey + 1, side="right")
    # next column: cells (ix + 1, iy − 1 … iy + 1)
    lo_next = np.searchsorted(skey, skey + stride - 1, side="left")
    hi_next = np.searchsorted(skey, skey + stride + 1, side="right")
    starts = np.concatenate((lo_own, lo_next))
    counts = np.maximum(np.concatenate((hi_own, hi_next)) - starts, 0)
    total = int(counts.sum())
    if total == 0:
        return empty, empty
    first = np.repeat(np.concatenate((pos, pos)), counts)
    offsets = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    second = np.repeat(starts, counts) + offsets
    a, b = order[first], order[second]
    dx = x[a] - x[b]
    dy = y[a] - y[b]
    near = (np.abs(dx) < d) & (np.abs(dy) < d)
    a, b, dx, dy = a[near], b[near], dx[near], dy[near]
    close = np.hypot(dx, dy) < d
    return a[close], b[close]
