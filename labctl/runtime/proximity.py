"""Pairs of bodies closer than a distance, with uniform grids instead of all pairs.

Pure numpy, O(N + candidates). Four grids of cell size ~2d [m], shifted by half a cell in x and in y:
two bodies closer than d (|Δx| < d and |Δy| < d) share a cell in at least one of them (in each
axis, at most one of the two shifts puts a cell border between coordinates less than d apart).
Per grid the bodies are sorted by cell key and equal neighbours in that order are the
candidates; each candidate gets the scalar supervisor's test, in its order: |Δx| < d and
|Δy| < d and hypot(Δx, Δy) < d. :class:`ProximityGrid` keeps each grid's order from the
previous call, so bodies that moved little are re-sorted in nearly linear time.

:class:`NeighbourList` (a Verlet list) calls the grids only now and then: it keeps the pairs
closer than d + skin and, while no body has moved more than skin/2 since, tests only those
(a pair closer than d now was closer than d + skin then).
"""

from __future__ import annotations

import numpy as np

from labctl.core.formation_array import all_of, any_of

_MAX_CELL = 2**30
"""Cell indices are clipped to ±2³⁰: far-away bodies share edge cells (still tested exactly)."""
_SHIFTS = ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0))


class ProximityGrid:
    """Close pairs among N bodies, call after call (the grids' orders are kept between calls)."""

    def __init__(self) -> None:
        self._orders: list[np.ndarray | None] = [None] * len(_SHIFTS)

    def pairs(self, x: np.ndarray, y: np.ndarray, d: float, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (a, b), a < b, of valid points closer than d [m], each unordered pair once."""
        n = len(x)
        empty = np.zeros(0, dtype=np.intp)
        if n < 2 or not d > 0.0:
            return empty, empty
        cell = 2.0 * d * (1.0 + 1e-9)  # borders of the two shifts a hair more than d apart: rounding cannot split a pair twice
        u, v = x / cell, y / cell
        if max(float(np.abs(u).max()), float(np.abs(v).max())) >= _MAX_CELL:
            u = np.clip(u, -_MAX_CELL, _MAX_CELL)
            v = np.clip(v, -_MAX_CELL, _MAX_CELL)
        stride = float(2 * _MAX_CELL + 4)  # keys below 2^62: exact in int64, as floats they would not be
        first: list[np.ndarray] = []
        second: list[np.ndarray] = []
        sentinel = None if valid is None or all_of(valid) else np.flatnonzero(~valid)
        cells_u = (np.floor(u).astype(np.int64), np.floor(u + 0.5).astype(np.int64))
        cells_v = (np.floor(v).astype(np.int64), np.floor(v + 0.5).astype(np.int64))
        for g, (sx, sy) in enumerate(_SHIFTS):
            key = cells_u[int(sx)] * np.int64(stride) + cells_v[int(sy)]
            if sentinel is not None:
                key[sentinel] = np.iinfo(np.int64).max - sentinel  # invalid bodies: a cell of their own
            previous = self._orders[g]
            if previous is None or len(previous) != n:
                order = np.argsort(key, kind="stable")
            else:
                order = previous[np.argsort(key[previous], kind="stable")]
            self._orders[g] = order
            skey = key[order]
            k = 1
            while k < n:
                same = np.flatnonzero(skey[k:] == skey[:-k])
                if len(same) == 0:
                    break
                first.append(order[same])
                second.append(order[same + k])
                k += 1
        if not first:
            return empty, empty
        a = np.concatenate(first)
        b = np.concatenate(second)
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        code = np.unique(lo.astype(np.int64) * n + hi)
        a, b = code // n, code % n
        dx = x[a] - x[b]
        dy = y[a] - y[b]
        near = (np.abs(dx) < d) & (np.abs(dy) < d)
        a, b, dx, dy = a[near], b[near], dx[near], dy[near]
        close = np.hypot(dx, dy) < d
        return a[close].astype(np.intp), b[close].astype(np.intp)


class NeighbourList:
    """Close pairs call after call, with the grid rebuilt only when a body moved > skin/2 [m] or
    a body is valid for the first time. The list holds only bodies that have ever been valid:
    the placeholders of bodies never seen (all at one point) would otherwise all pair up."""

    def __init__(self, d: float, skin: float | None = None) -> None:
        self.d = d
        self.skin = 2.0 * d if skin is None else skin
        self.grid = ProximityGrid()
        self.rebuilds = 0
        self._seen: np.ndarray | None = None
        self._x0: np.ndarray | None = None
        self._y0: np.ndarray | None = None
        self._a = self._b = np.zeros(0, dtype=np.intp)

    def pairs(self, x: np.ndarray, y: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (a, b), a < b, of valid points closer than d [m]; x, y of every body."""
        d = self.d
        if len(x) < 2 or not d > 0.0:
            empty = np.zeros(0, dtype=np.intp)
            return empty, empty
        x0, y0, seen = self._x0, self._y0, self._seen
        if seen is None or len(seen) != len(x):
            seen = self._seen = np.zeros(len(x), dtype=bool)
        if (x0 is None or len(x0) != len(x) or any_of(valid & ~seen)
                or not _within(x - x0, y - y0, 0.5 * self.skin)):
            seen |= valid
            self._a, self._b = self.grid.pairs(x, y, d + self.skin, seen)
            self._x0, self._y0 = x.copy(), y.copy()
            self.rebuilds += 1
        a, b = self._a, self._b
        if len(a) == 0:
            return a, b
        keep = valid[a] & valid[b]
        a, b = a[keep], b[keep]
        dx = x[a] - x[b]
        dy = y[a] - y[b]
        near = (np.abs(dx) < d) & (np.abs(dy) < d)
        a, b, dx, dy = a[near], b[near], dx[near], dy[near]
        close = np.hypot(dx, dy) < d
        return a[close], b[close]


def _within(dx: np.ndarray, dy: np.ndarray, r: float) -> bool:
    """Every displacement (dx, dy) [m] shorter than r, with a margin for rounding."""
    return bool((dx * dx + dy * dy).max() <= (r * (1.0 - 1e-9)) ** 2)


def close_pairs(x: np.ndarray, y: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (a, b), a < b, of points closer than d [m] (each unordered pair once)."""
    return ProximityGrid().pairs(x, y, d)
