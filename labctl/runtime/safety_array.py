"""The safety supervisor of :mod:`.safety` over arrays of robots (numpy).

Same rules, same events, same order as :class:`.safety.SafetySupervisor` (its module docstring
is the specification): pose checks per body (:class:`.pose_gate_array.ArrayPoseGate`),
stale / stale leader up the chain, geofence, minimum distance on a uniform grid
(:func:`.proximity.close_pairs`, not all pairs), link down, no output, singular, out of view,
stops that run down the leader chain, latching, the resume hold, the wheel-speed and
wheel-acceleration limits. Reasons are bits of an integer per robot; the followers of a
stopped robot are found on the tree's preorder (a subtree is an interval of it), so a stop
runs down a chain of any depth in a few array operations.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from labctl.core.control import WheelGeometry
from labctl.core.formation import FormationGraph
from labctl.core.formation_array import OUT_OF_VIEW as S_OUT_OF_VIEW
from labctl.core.formation_array import SINGULAR as S_SINGULAR
from labctl.core.formation_array import FormationArrays, all_of, any_of
from labctl.runtime.ports import PoseFrame
from labctl.runtime.pose_gate_array import ArrayPoseGate
from labctl.runtime.proximity import NeighbourList
from labctl.runtime.safety import (
    ESTOP,
    GEOFENCE,
    LATCHING,
    LEADER_STOPPED,
    LINK_DOWN,
    MIN_DISTANCE,
    NO_OUTPUT,
    OUT_OF_VIEW,
    SINGULAR,
    STALE,
    STALE_LEADER,
    SafetyEvent,
    SafetyLimits,
)

_FIXED = (ESTOP, STALE, STALE_LEADER, LEADER_STOPPED, GEOFENCE, MIN_DISTANCE, LINK_DOWN, SINGULAR, OUT_OF_VIEW, NO_OUTPUT)


OTHER_REASONS = "other_stop_reasons"
"""The shared bit of extra-stop reasons beyond the 62nd distinct one (a replayed session or a
bus may carry any number of strings; the robot is stopped all the same)."""


class ReasonBits:
    """Stop reasons as bits of an int64: the fixed ones first, others (extra stops) as they come;
    past 62 distinct reasons the rest share the bit :data:`OTHER_REASONS`."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.bit: dict[str, int] = {}
        self._sets: dict[int, frozenset[str]] = {0: frozenset()}
        for name in _FIXED:
            self.of(name)

    def of(self, reason: str) -> int:
        b = self.bit.get(reason)
        if b is None:
            if len(self.names) >= 62:
                return self.of(OTHER_REASONS) if reason != OTHER_REASONS else self._last()
            b = self.bit[reason] = 1 << len(self.names)
            self.names.append(reason)
        return b

    def _last(self) -> int:
        b = self.bit[OTHER_REASONS] = 1 << len(self.names)
        self.names.append(OTHER_REASONS)
        return b

    def set_of(self, mask: int) -> frozenset[str]:
        hit = self._sets.get(mask)
        if hit is None:
            hit = self._sets[mask] = frozenset(n for i, n in enumerate(self.names) if mask >> i & 1)
        return hit


def _preorder(parent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position in preorder, end of subtree) per node of the forest ``parent`` (−1: a root)."""
    n = len(parent)
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for i, p in enumerate(parent):
        (roots if p < 0 else children[p]).append(i)
    tin = np.zeros(n, dtype=np.intp)
    tout = np.zeros(n, dtype=np.intp)
    clock = 0
    stack: list[tuple[int, bool]] = [(r, False) for r in reversed(roots)]
    while stack:
        node, done = stack.pop()
        if done:
            tout[node] = clock
            continue
        tin[node] = clock
        clock += 1
        stack.append((node, True))
        stack.extend((c, False) for c in reversed(children[node]))
    return tin, tout


class _Subtrees:
    """Which nodes have a marked node above them (strictly, or including themselves)."""

    def __init__(self, parent: np.ndarray) -> None:
        self.n = len(parent)
        self.tin, self.tout = _preorder(parent)

    def below(self, marked: np.ndarray, strict: bool) -> np.ndarray:
        idx = np.flatnonzero(marked)
        if len(idx) == 0:
            return np.zeros(self.n, dtype=bool)
        start = self.tin[idx] + (1 if strict else 0)
        diff = np.bincount(start, minlength=self.n + 1) - np.bincount(self.tout[idx], minlength=self.n + 1)
        return (np.cumsum(diff)[: self.n] > 0)[self.tin]


class ArraySafetyState:
    """What the supervisor remembers, as arrays (reason bit masks per robot), with scalar-style views."""

    def __init__(self, n: int, bits: ReasonBits, names: list[str], controlled: np.ndarray) -> None:
        self.latched = np.zeros(n, dtype=np.int64)
        self.stopped_mask = np.zeros(n, dtype=np.int64)
        self.clear_since = np.full(n, math.nan)
        self.last_r = np.zeros(n)
        self.last_l = np.zeros(n)
        self.estop_reason: str | None = None
        self._bits, self._names, self._controlled = bits, names, controlled

    @property
    def stopped(self) -> dict[str, frozenset[str]]:
        """Robot → reasons of its stop (resume hold included), in formation order."""
        mask = self.stopped_mask
        set_of, names = self._bits.set_of, self._names
        return {names[i]: set_of(int(mask[i])) for i in np.flatnonzero(mask)}

    def any_stopped(self) -> bool:
        return any_of(self.stopped_mask)


class ArraySafetySupervisor:
    """Checks frames and commands for the robots of one formation, over arrays (graph order)."""

    def __init__(
        self,
        limits: SafetyLimits,
        graph: FormationGraph,
        geometry: Mapping[str, WheelGeometry],
        h: float,
        controlled: Iterable[str] | None = None,
        leader_chain: str = "full",
    ) -> None:
        self.limits = limits
        self.graph = graph
        self.h = h
        names = self.names = list(graph.order)
        n = self.n = len(names)
        index = {nm: i for i, nm in enumerate(names)}
        wanted = set(names if controlled is None else controlled)
        self.robots = [r for r in names if r in wanted]
        self.controlled = np.array([nm in wanted for nm in names])
        self.index = index
        leader = np.array([-1 if graph.leader_of[nm] is None else index[graph.leader_of[nm]] for nm in names], dtype=np.intp)
        self.leader = leader
        self.full_chain = leader_chain != "direct"
        self._tree = _Subtrees(leader)
        ctl_parent = np.where((leader >= 0) & self.controlled[np.maximum(leader, 0)] & self.controlled, leader, -1)
        self._halt_tree = _Subtrees(ctl_parent)
        self.bits = ReasonBits()
        self.state = ArraySafetyState(n, self.bits, names, self.controlled)
        self.events: list[SafetyEvent] = []
        geoms = [geometry[nm] for nm in names]
        self.radius = np.array([g.wheel_radius for g in geoms])
        self.half_base = np.array([g.half_base for g in geoms])
        self.wheel_base = np.array([g.wheel_base for g in geoms])
        self.w_max = np.array([g.wheel_speed_max for g in geoms])
        self._max_wheel_step = limits.wheel_accel_max * h
        latch = 0
        for reason in LATCHING:
            latch |= self.bits.of(reason)
        self._latching = latch
        self.poses = ArrayPoseGate(
            names, h, limits.stale_pose_s, limits.max_body_speed_mps, limits.max_body_turn_rate_rad_s,
            limits.resume_samples, limits.offset_window_s,
        )
        self._neighbours = NeighbourList(limits.min_distance_m)
        self._uncontrolled = None if all_of(self.controlled) else ~self.controlled

    def drain_events(self) -> list[SafetyEvent]:
        out, self.events = self.events, []
        return out

    def ingest(self, frame: PoseFrame | None, tick: int, now: float) -> np.ndarray:
        """Check the frame's samples per body; return the mask of poses fresh at ``now`` [s]."""
        poses = self.poses
        fresh = poses.ingest(frame, now)
        if poses.first_seen:
            for body, key in poses.first_seen:
                self.events.append(SafetyEvent(tick, now, "reject", body, key))
            poses.first_seen.clear()
        return fresh

    def estop(self, tick: int, now: float, reason: str) -> None:
        st = self.state
        if st.estop_reason is None:
            self.events.append(SafetyEvent(tick, now, "estop", None, reason))
        st.estop_reason = reason
        st.latched[self.controlled] |= self.bits.of(ESTOP)

    def clear(self, tick: int, now: float, reason: str = "cleared") -> None:
        self.events.append(SafetyEvent(tick, now, "clear", None, reason))
        self.state.estop_reason = None
        self.state.latched[:] = 0

    @property
    def estopped(self) -> bool:
        return self.state.estop_reason is not None

    def _link_mask(self, link_up: Mapping[str, bool] | np.ndarray) -> np.ndarray:
        """link_up.get(name, False) per robot, as a mask (an array passes through)."""
        if isinstance(link_up, np.ndarray):
            return link_up
        return np.fromiter(map(link_up.get, self.names), dtype=bool, count=self.n)

    def _conditions(self, fresh: np.ndarray, x: np.ndarray, y: np.ndarray, out: FormationArrays, link: np.ndarray) -> np.ndarray:
        """Reason bits per robot (0: none) for the robots this supervisor controls."""
        lim, bit = self.limits, self.bits.bit
        cond = np.where(fresh, 0, bit[STALE]).astype(np.int64)
        fence = lim.geofence
        if fence is not None:
            (x_lo, x_hi), (y_lo, y_hi) = fence
            outside = fresh & ~((x_lo <= x) & (x <= x_hi) & (y_lo <= y) & (y <= y_hi))
            cond[outside] |= bit[GEOFENCE]
        if self.full_chain:
            stale_up = self._tree.below(~fresh, strict=True)
        else:
            leader = self.leader
            stale_up = (leader >= 0) & ~fresh[np.maximum(leader, 0)]
        cond[stale_up] |= bit[STALE_LEADER]
        cond[~link] |= bit[LINK_DOWN]
        computed = out.computed
        cond[~computed] |= bit[NO_OUTPUT]
        status = out.status
        cond[computed & (status == S_SINGULAR)] |= bit[SINGULAR]
        if lim.stop_on_out_of_view:
            cond[computed & (status == S_OUT_OF_VIEW)] |= bit[OUT_OF_VIEW]
        a, b = self._neighbours.pairs(x, y, fresh)
        if len(a):
            cond[a] |= bit[MIN_DISTANCE]
            cond[b] |= bit[MIN_DISTANCE]
        if self._uncontrolled is not None:
            cond[self._uncontrolled] = 0
        return cond

    def decide(
        self,
        tick: int,
        now: float,
        fresh: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
        out: FormationArrays,
        link_up: Mapping[str, bool] | np.ndarray,
        extra_stops: Mapping[str, str] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Applied (v [m/s], ω [rad/s]) per robot in graph order; 0 for stopped and uncontrolled robots."""
        st, lim = self.state, self.limits
        cond = self._conditions(fresh, x, y, out, self._link_mask(link_up))
        if extra_stops:
            for name, reason in extra_stops.items():
                i = self.index.get(name)
                if i is not None and self.controlled[i]:
                    cond[i] |= self.bits.of(reason)
        latched = st.latched
        if not (any_of(cond) or any_of(latched) or any_of(st.stopped_mask)):
            return self._limit(self.controlled, out.cmd0, out.cmd1)  # nothing to stop, hold or resume
        halted = self._halt_tree.below((cond != 0) | (latched != 0), strict=False)
        leader = self.leader
        leader_halted = (leader >= 0) & halted[np.maximum(leader, 0)] & self.controlled
        cond[leader_halted] |= self.bits.bit[LEADER_STOPPED]
        latched |= cond & (-1 if lim.resume == "manual" else self._latching)
        active = cond | latched
        was = st.stopped_mask
        stopping = active != 0
        st.clear_since[stopping] = math.nan
        changed = stopping & (was != active)
        new_bits = np.where(changed, active & ~was, 0)
        holding = ~stopping & (was != 0)
        resumed = np.zeros(self.n, dtype=bool)
        if any_of(holding):
            since = st.clear_since
            start = holding & np.isnan(since)
            since[start] = now
            passed = holding & ~(now - since < lim.resume_hold_s - 1e-12)
            resumed = passed
            holding = holding & ~passed
            since[passed] = math.nan
        report = np.flatnonzero((new_bits != 0) | resumed)
        if len(report):
            names, set_of = self.names, self.bits.set_of
            for i in report:
                if resumed[i]:
                    self.events.append(SafetyEvent(tick, now, "resume", names[i], "all clear"))
                else:
                    reasons = ", ".join(sorted(set_of(int(new_bits[i]))))
                    self.events.append(SafetyEvent(tick, now, "stop", names[i], reasons))
        st.stopped_mask = np.where(stopping, active, np.where(resumed, 0, was))
        moving = self.controlled & ~stopping & ~holding
        v, w = self._limit(moving, out.cmd0, out.cmd1)
        return v, w

    def _limit(self, moving: np.ndarray, v: np.ndarray, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Wheel-speed limit (keeping direction) and wheel-acceleration limit [rad/s²], as ``_limit``."""
        st = self.state
        r = self.radius
        half = self.half_base * omega
        w_r, w_l = (v + half) / r, (v - half) / r
        peak = (np.abs(v) + np.abs(half)) / r
        over = peak > self.w_max
        any_over = bool(any_of(over))
        if any_over:
            scale = self.w_max / peak
            w_r = np.where(over, w_r * scale, w_r)
            w_l = np.where(over, w_l * scale, w_l)
        prev_r, prev_l = st.last_r, st.last_l
        dr, dl = w_r - prev_r, w_l - prev_l
        big = np.maximum(np.abs(dr), np.abs(dl))
        step = self._max_wheel_step
        fast = big > step
        if any_of(fast):
            scale = step / big
            w_r = np.where(fast, prev_r + dr * scale, w_r)
            w_l = np.where(fast, prev_l + dl * scale, w_l)
            changed = over | fast
        elif any_over:
            changed = over
        else:
            changed = None
        if changed is not None:
            v = np.where(changed, 0.5 * r * (w_r + w_l), v)
            omega = np.where(changed, r * (w_r - w_l) / self.wheel_base, omega)
        if all_of(moving):
            st.last_r, st.last_l = w_r, w_l
            return v, omega
        ctl = self.controlled
        st.last_r = np.where(moving, w_r, np.where(ctl, 0.0, prev_r))
        st.last_l = np.where(moving, w_l, np.where(ctl, 0.0, prev_l))
        return np.where(moving, v, 0.0), np.where(moving, omega, 0.0)

    def stopped_robots(self) -> dict[str, frozenset[str]]:
        return self.state.stopped

    def holding_robots(self) -> frozenset[str]:
        """Robots in their resume hold after the last decide, as ``SafetySupervisor.holding_robots``."""
        names = self.names
        return frozenset(names[i] for i in np.flatnonzero(~np.isnan(self.state.clear_since)))

    def rejection_counts(self) -> dict[str, int]:
        return self.poses.counts

    def fault_counts(self) -> dict[str, int]:
        return self.poses.counts
