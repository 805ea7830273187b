"""The per-body pose checks of :mod:`.pose_checks` over arrays of bodies (numpy).

Same rules, same order, same counters as :class:`.pose_checks.PoseGate` (see its module
docstring for the rules); each body's track is a row of preallocated arrays instead of a
``BodyTrack``. Bodies are indexed by ``names`` (the graph's order). A frame whose ``poses``
is a :class:`PoseArray` over the same names goes in without any per-body Python work; a
plain mapping is converted once (its bodies in ``names`` order is the quick case).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from itertools import chain, repeat

import numpy as np

from labctl.core.formation_array import all_of, any_of, wrap_array
from labctl.core.kinematics import Pose
from labctl.runtime.ports import PoseFrame
from labctl.runtime.pose_checks import (
    _BUCKETS,
    CAPTURE_AHEAD,
    CAPTURE_NOT_ADVANCING,
    CAUSES,
    COUNTER_NOT_ADVANCING,
    COUNTER_RESET,
    MAX_OFFSET_RISE,
    NON_FINITE,
    POSE_JUMP,
    TOO_OLD,
    UNKNOWN_BODY,
)

_CAUSE = {c: i for i, c in enumerate(CAUSES)}


class PoseArray(Mapping[str, Pose]):
    """Poses of named bodies as arrays: a ``PoseFrame.poses`` the array gate reads directly.

    names: body names; xyt: (N, 3) array [m, m, rad]; present: mask of bodies in the frame
    (an occluded body is absent). As a mapping it yields ``Pose`` objects (scalar consumers).
    """

    def __init__(self, names: Sequence[str], xyt: np.ndarray, present: np.ndarray | None = None) -> None:
        self.names = names
        self.xyt = xyt
        self.present = np.ones(len(names), dtype=bool) if present is None else present

    def __getitem__(self, name: str) -> Pose:
        i = self._index().get(name)
        if i is None or not self.present[i]:
            raise KeyError(name)
        x, y, t = self.xyt[i]
        return Pose(float(x), float(y), float(t))

    def _index(self) -> dict[str, int]:
        index = getattr(self, "_idx", None)
        if index is None:
            index = self._idx = {n: i for i, n in enumerate(self.names)}
        return index

    def __iter__(self) -> Iterator[str]:
        names = self.names
        return (names[i] for i in np.flatnonzero(self.present))

    def __len__(self) -> int:
        return int(np.count_nonzero(self.present))


def _pick(v, mask: np.ndarray):
    """v[mask] for a per-sample array; a frame-wide scalar as it is."""
    return v if np.ndim(v) == 0 else v[mask]


class ArrayPoseGate:
    """Checks every body's sample of a frame at once; keeps the tracks as arrays."""

    def __init__(
        self,
        names: Sequence[str],
        h: float,
        stale_pose_s: float,
        max_body_speed_mps: float,
        max_body_turn_rate_rad_s: float,
        resume_samples: int = 3,
        offset_window_s: float = 5.0,
    ) -> None:
        self.names = list(names)
        self.index = {n: i for i, n in enumerate(self.names)}
        n = self.n = len(self.names)
        self.h = h
        self.stale = stale_pose_s
        self.v_max = max_body_speed_mps
        self.w_max = max_body_turn_rate_rad_s
        self.resume_samples = max(int(resume_samples), 1)
        self.window = offset_window_s
        self.exists = np.zeros(n, dtype=bool)
        self.counter = np.zeros(n, dtype=np.int64)
        self.capture = np.full(n, -math.inf)
        self.receive = np.full(n, -math.inf)
        self.prev = np.zeros((3, n))
        self.x, self.y, self.theta = np.zeros(n), np.zeros(n), np.zeros(n)
        self.mapped = np.full(n, -math.inf)
        self.recovering = np.zeros(n, dtype=bool)
        self.streak = np.zeros(n, dtype=np.int64)
        self.buckets = np.zeros((n, _BUCKETS))
        self.n_buckets = np.zeros(n, dtype=np.int64)
        self.bucket_start = np.full(n, -math.inf)
        self.o_min = np.full(n, math.inf)
        self.o_min_at = np.full(n, -math.inf)
        self.count_table = np.zeros((n, len(CAUSES)), dtype=np.int64)
        self.unknown = 0
        self.key_order: list[tuple[int, int]] = []
        """(body index, cause index) in the order each key was first counted (-1, -1: unknown_body)."""
        self.first_seen: list[tuple[str | None, str]] = []
        self.order = np.zeros(0, dtype=np.intp)
        """Body indices in the order their tracks began (the scalar gate's dict order)."""
        self._all = np.arange(n)

    # -- the frame as arrays ---------------------------------------------------------------
    def _samples(self, frame: PoseFrame):
        """(body index, x, y, θ, frame position) of known bodies; unknown bodies are counted."""
        poses = frame.poses
        if isinstance(poses, PoseArray) and poses.names is not None and len(poses.names) == self.n and (
            poses.names is self.names or list(poses.names) == self.names
        ):
            idx = np.flatnonzero(poses.present)
            xyt = poses.xyt[idx] if len(idx) != self.n else poses.xyt
            return idx, xyt[:, 0], xyt[:, 1], xyt[:, 2], idx, []
        keys = list(poses)
        m = len(keys)
        flat = np.fromiter(chain.from_iterable(poses.values()), dtype=np.float64, count=3 * m).reshape(m, 3)
        if keys == self.names:
            return self._all, flat[:, 0], flat[:, 1], flat[:, 2], self._all, []
        idx = np.fromiter(map(self.index.get, keys, repeat(-1, m)), dtype=np.intp, count=m)
        known = idx >= 0
        if all_of(known) and m <= self.n:  # bodies missing, none unknown: positions are 0 … m−1
            return idx, flat[:, 0], flat[:, 1], flat[:, 2], self._all[:m], []
        unknown = list(np.flatnonzero(~known))
        pos = np.flatnonzero(known)
        return idx[known], flat[known, 0], flat[known, 1], flat[known, 2], pos, unknown

    def _stamps(self, frame: PoseFrame, idx: np.ndarray):
        """(counter, capture [s], receive [s], has capture): scalars for a frame's own stamps,
        arrays per sample when the frame has per-body ``stamps``."""
        m = len(idx)
        stamps = frame.stamps
        c0 = frame.capture_time
        if stamps is None:
            r = float(frame.receive_time)
            return int(frame.frame_number), (r if c0 is None else float(c0)), r, c0 is not None
        n = np.empty(m, dtype=np.int64)
        c = np.empty(m)
        r = np.empty(m)
        has = np.empty(m, dtype=bool)
        names = self.names
        for j, i in enumerate(idx):
            st = stamps.get(names[i])
            ni, ci, ri = (frame.frame_number, c0, frame.receive_time) if st is None else st
            n[j], r[j] = ni, ri
            has[j] = ci is not None
            c[j] = ri if ci is None else ci
        return n, c, r, has

    # -- the checks --------------------------------------------------------------------------
    def ingest(self, frame: PoseFrame | None, now: float) -> np.ndarray:
        """Check the frame's samples; return the mask of bodies fresh at ``now`` [s].

        Accepted poses are in ``x``, ``y``, ``theta`` (arrays, updated in place)."""
        stale = self.stale
        if frame is not None and len(frame.poses):
            self._check(frame, now)
        return self.exists & (self.mapped >= now - stale - 1e-12) & ~self.recovering

    def _check(self, frame: PoseFrame, now: float) -> None:
        stale, h = self.stale, self.h
        odc = frame.capture_on_daemon_clock
        idx, x, y, th, position, unknown = self._samples(frame)
        events: list[tuple[int, int, int]] = []  # (frame position, order, key) of first-time counts
        for p in unknown:
            self.unknown += 1
            if self.unknown == 1:
                self.key_order.append((-1, -1))
                events.append((p, 0, -1))
        finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(th)
        if not all_of(finite):
            bad = ~finite
            self._count(idx[bad], _CAUSE[NON_FINITE], position[bad], events)
            idx, x, y, th, position = idx[finite], x[finite], y[finite], th[finite], position[finite]
        if len(idx):
            self._check_known(frame, now, idx, x, y, th, position, odc, stale, h, events)
        if events:
            events.sort()
            names = self.names
            for _, _, key in events:
                if key < 0:
                    self.first_seen.append((None, UNKNOWN_BODY))
                else:
                    body, cause = divmod(key, len(CAUSES))
                    self.first_seen.append((names[body], f"{names[body]}.{CAUSES[cause]}"))

    def _count(self, bodies: np.ndarray, cause: int, position: np.ndarray, events: list, order: int = 1) -> None:
        table = self.count_table
        table[bodies, cause] += 1
        first = np.flatnonzero(table[bodies, cause] == 1)
        for j in first:
            b = int(bodies[j])
            self.key_order.append((b, cause))
            events.append((int(position[j]), order, b * len(CAUSES) + cause))

    def _check_known(self, frame, now, idx, x, y, th, position, odc, stale, h, events) -> None:
        n, c, r, has_cap = self._stamps(frame, idx)
        if np.ndim(c) == 0 and self._accept_all(now, idx, x, y, th, n, c, r, has_cap, odc):
            return
        exists = self.exists[idx]
        counter, capture, receive = self.counter[idx], self.capture[idx], self.receive[idx]
        o_min = self.o_min[idx]
        recovering = self.recovering[idx]
        streak = self.streak[idx]
        offset_min = 0.0 if odc else o_min
        cause = np.full(len(idx), -1, dtype=np.int64)
        back = exists & (n <= counter)
        reset = back & has_cap & (c > capture) & (r - c - offset_min <= stale)
        cause[back & ~reset] = _CAUSE[COUNTER_NOT_ADVANCING]
        if any_of(reset):
            self._count(idx[reset], _CAUSE[COUNTER_RESET], position[reset], events, order=0)
            recovering = recovering | reset
            streak[reset] = 0
        alive = cause < 0
        cause[alive & exists & has_cap & (c <= capture)] = _CAUSE[CAPTURE_NOT_ADVANCING]
        alive = cause < 0
        cause[alive & exists & ((c - capture) - (r - receive) > stale)] = _CAUSE[CAPTURE_AHEAD]
        alive = cause < 0
        o = r - c
        o_eff = np.zeros(len(idx)) if odc else np.where(o_min <= o, o_min, o)
        cause[alive & (o - o_eff > stale)] = _CAUSE[TOO_OLD]
        alive = cause < 0
        went_stale = alive & ~recovering & exists & (now - self.mapped[idx] > stale + 1e-12)
        recovering = recovering | went_stale
        streak[went_stale] = 0
        use_prev = alive & exists & ~(recovering & (streak == 0))
        if any_of(use_prev):
            prev = self.prev[:, idx]
            dt = c - capture
            dt = np.where(dt < h, h, dt)
            turn = wrap_array(th - prev[2])
            jump = (use_prev & ((np.hypot(x - prev[0], y - prev[1]) > self.v_max * dt) | (np.abs(turn) > self.w_max * dt)))
            cause[jump] = _CAUSE[POSE_JUMP]
        rejected = cause >= 0
        if any_of(rejected):
            streak[rejected] = 0
            for code in np.unique(cause[rejected]):
                sel = cause == code
                self._count(idx[sel], int(code), position[sel], events)
        ok = ~rejected
        a = idx[ok]
        began = ~exists[ok]
        if any_of(began):
            self.order = np.concatenate((self.order, a[began]))
        self.exists[a] = True
        self.counter[a], self.capture[a], self.receive[a] = _pick(n, ok), _pick(c, ok), _pick(r, ok)
        self.prev[0, a], self.prev[1, a], self.prev[2, a] = x[ok], y[ok], th[ok]
        if not odc:
            self._note_offsets(a, np.broadcast_to(o, ok.shape)[ok], np.broadcast_to(r, ok.shape)[ok])
        rec_ok = recovering[ok]
        streak_ok = streak[ok] + rec_ok
        done = rec_ok & (streak_ok >= self.resume_samples)
        streak_ok[done] = 0
        take = ~rec_ok | done
        self.recovering[idx] = recovering
        self.recovering[a[done]] = False
        self.streak[idx] = streak
        self.streak[a] = streak_ok
        t = a[take]
        self.x[t], self.y[t], self.theta[t] = x[ok][take], y[ok][take], th[ok][take]
        self.mapped[t] = np.broadcast_to(c, ok.shape)[ok][take] + o_eff[ok][take]

    def _accept_all(self, now: float, idx, x, y, th, n: int, c: float, r: float, has_cap: bool, odc: bool) -> bool:
        """The common frame — every body of it tracked, none resuming, nothing to reject — accepted
        in a few array operations; False (nothing changed) when any sample needs the full checks.

        The same tests as the full path, on all the frame's bodies at once (frame-wide stamps
        n, c, r); ``idx`` is every body (then slices, no gathers) or the bodies present."""
        sel = slice(None) if idx is self._all else idx
        if len(self.order) != self.n and not all_of(self.exists[sel]):
            return False
        if any_of(self.recovering[sel]):
            return False
        stale = self.stale
        capture, receive = self.capture[sel], self.receive[sel]
        if any_of(n <= self.counter[sel]) or (has_cap and any_of(c <= capture)):
            return False
        if any_of((c - capture) - (r - receive) > stale):
            return False
        o = r - c
        o_eff = np.zeros(len(idx)) if odc else np.minimum(self.o_min[sel], o)
        if any_of(o - o_eff > stale) or any_of(now - self.mapped[sel] > stale + 1e-12):
            return False
        dt = c - capture
        dt = np.where(dt < self.h, self.h, dt)
        prev = self.prev[:, sel]
        if any_of(np.hypot(x - prev[0], y - prev[1]) > self.v_max * dt):
            return False
        if any_of(np.abs(wrap_array(th - prev[2])) > self.w_max * dt):
            return False
        self.counter[sel] = n
        self.capture[sel] = c
        self.receive[sel] = r
        self.prev[0, sel], self.prev[1, sel], self.prev[2, sel] = x, y, th
        if not odc:
            span = self.window / _BUCKETS
            nb = self.n_buckets[sel]
            if not (all_of(nb > 0) and all_of(r - self.bucket_start[sel] < span) and not any_of(o < self.buckets[idx, nb - 1])):
                m = len(idx)
                self._note_offsets(idx, np.full(m, o), np.full(m, r))
        self.x[sel], self.y[sel], self.theta[sel] = x, y, th
        self.mapped[sel] = c + o_eff
        return True

    def _note_offsets(self, a: np.ndarray, o: np.ndarray, r: np.ndarray) -> None:
        """BodyTrack.note_offset for every accepted sample: the windowed minimum of o = r − c [s]."""
        span = self.window / _BUCKETS
        nb = self.n_buckets[a]
        same = (nb > 0) & (r - self.bucket_start[a] < span)
        if any_of(same):
            s, os_, rs = a[same], o[same], r[same]
            last = nb[same] - 1
            lower = os_ < self.buckets[s, last]
            s, os_, rs, last = s[lower], os_[lower], rs[lower], last[lower]
            self.buckets[s, last] = os_
            better = os_ < self.o_min[s]
            self.o_min[s[better]] = os_[better]
            self.o_min_at[s[better]] = rs[better]
        new = ~same
        if not any_of(new):
            return
        s, os_, rs, count = a[new], o[new], r[new], nb[new]
        self.bucket_start[s] = rs
        grow = count < _BUCKETS
        g, og, rg = s[grow], os_[grow], rs[grow]
        self.buckets[g, count[grow]] = og
        self.n_buckets[g] += 1
        better = og < self.o_min[g]
        self.o_min[g[better]] = og[better]
        self.o_min_at[g[better]] = rg[better]
        full = ~grow
        if any_of(full):
            f, of, rf = s[full], os_[full], rs[full]
            self.buckets[f, :-1] = self.buckets[f, 1:]
            self.buckets[f, -1] = of
            lowest = self.buckets[f].min(axis=1)
            current = self.o_min[f]
            risen = current + MAX_OFFSET_RISE * (rf - self.o_min_at[f])
            capped = np.where(risen < lowest, risen, lowest)
            self.o_min[f] = np.where(lowest > current, capped, lowest)
            self.o_min_at[f] = rf

    # -- counters ---------------------------------------------------------------------------
    @property
    def counts(self) -> dict[str, int]:
        """Running totals by ``<body>.<cause>`` (``unknown_body`` alone), first-counted order."""
        out: dict[str, int] = {}
        names, table = self.names, self.count_table
        for body, cause in self.key_order:
            if body < 0:
                out[UNKNOWN_BODY] = self.unknown
            else:
                out[f"{names[body]}.{CAUSES[cause]}"] = int(table[body, cause])
        return out
