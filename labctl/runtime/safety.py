"""Safety supervisor: between the controllers and the robot links. Pure: no clock, no I/O.

Per tick k (control time t = k·h [s]):

1. ``ingest(frame, now)`` checks the newest pose frame per body (:mod:`.pose_checks`):
   NaN/inf poses, unknown bodies, counters or capture times that do not advance, samples
   older than ``stale_pose_s`` (capture time on the source's clock, judged against the
   quickest delivery seen: see :mod:`.pose_checks`, *Age*) and jumps faster than physics
   allows are rejected; a body that went stale resumes only after ``resume_samples``
   consecutive good samples. Every rejection is counted as ``<body>.<cause>``
   (:meth:`SafetySupervisor.rejection_counts`) and reported once per key as an event.
2. ``decide(k, results, link_up)`` turns controller commands into applied commands: a robot
   is stopped while any reason holds — e-stop (latched), stale pose of itself or of any robot
   up its leader chain, its leader stopped for any reason (``leader_stopped``, below),
   geofence, minimum distance, near-singular or out-of-view formation, link down, no
   controller output. Moving robots get wheel-speed and wheel-acceleration limits.
   Geofence and minimum-distance stops latch until ``clear``; with ``resume: manual``
   every stop latches. A robot resumes only after ``resume_hold_s`` without any reason.

Followers of a stopped robot stop: robots are decided in formation order, and a robot whose
leader (controlled by this supervisor) has any stop reason this tick gets ``leader_stopped``,
so a stop runs down the whole chain below it. The reason goes when the leader's reasons go
(not when its resume hold ends), so a leader and its followers wait out their holds together
and resume on the same tick. A leader this supervisor does not control (an agent's, with
``leader_chain: direct``) is known stopped only through ``extra_stops`` (reason
:data:`LEADER_STOPPED`) or through its stale pose.

Every stop, resume and rejection is a :class:`SafetyEvent` with its tick and reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping

from labctl.core.control import STATUS_OK, STATUS_OUT_OF_VIEW, STATUS_SINGULAR, WheelGeometry
from labctl.core.formation import FormationGraph, RobotResult
from labctl.core.kinematics import Pose, Vector2
from labctl.runtime.pose_checks import PoseGate
from labctl.runtime.ports import PoseFrame

ESTOP = "estop"
STALE = "stale_pose"
STALE_LEADER = "stale_leader"
LEADER_STOPPED = "leader_stopped"
GEOFENCE = "geofence"
MIN_DISTANCE = "min_distance"
LINK_DOWN = "link_down"
SINGULAR = "singular"
OUT_OF_VIEW = "out_of_view"
NO_OUTPUT = "no_controller_output"
LATCHING = frozenset({ESTOP, GEOFENCE, MIN_DISTANCE})


@dataclass(frozen=True)
class SafetyLimits:
    """Limits in SI units. geofence: ((x_min, x_max), (y_min, y_max)) [m] or None.

    resume_samples: consecutive good samples a stale body needs to resume; offset_window_s:
    receive-time window [s] of the capture-clock offset minimum (see :mod:`.pose_checks`)."""

    stale_pose_s: float = 0.05
    max_body_speed_mps: float = 3.0
    max_body_turn_rate_rad_s: float = 30.0
    wheel_accel_max: float = 400.0
    geofence: tuple[tuple[float, float], tuple[float, float]] | None = ((-2.5, 2.5), (-2.0, 2.0))
    min_distance_m: float = 0.1
    stop_on_out_of_view: bool = True
    resume: str = "auto"
    resume_hold_s: float = 0.2
    resume_samples: int = 3
    offset_window_s: float = 5.0


@dataclass(frozen=True)
class SafetyEvent:
    """Something the supervisor did: kind is 'stop', 'resume', 'reject', 'estop', 'clear'."""

    tick: int
    time_s: float
    kind: str
    robot: str | None
    reason: str


@dataclass
class SafetyState:
    """What the supervisor remembers between ticks."""

    latched: dict[str, set[str]] = field(default_factory=dict)
    stopped: dict[str, frozenset[str]] = field(default_factory=dict)
    clear_since: dict[str, float] = field(default_factory=dict)
    last_wheels: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Wheel speeds (right, left) [rad/s] last applied per robot; (0, 0) before its first command."""
    estop_reason: str | None = None


class SafetySupervisor:
    """Checks frames and commands for the robots of one formation."""

    def __init__(
        self,
        limits: SafetyLimits,
        graph: FormationGraph,
        geometry: Mapping[str, WheelGeometry],
        h: float,
        controlled: Iterable[str] | None = None,
        leader_chain: str = "full",
    ) -> None:
        """``controlled``: the robots this supervisor commands (default all); ``leader_chain``:
        'full' stops a robot when any robot up its leader chain is stale (central daemon),
        'direct' only for its own leader (an agent: upstream agents stop their own robots)."""
        self.limits = limits
        self.graph = graph
        self.geometry = dict(geometry)
        self.h = h
        wanted = set(graph.order if controlled is None else controlled)
        self.robots = [r for r in graph.order if r in wanted]
        self.known = set(graph.order)
        self.state = SafetyState(latched={r: set() for r in self.robots}, last_wheels={r: (0.0, 0.0) for r in self.robots})
        self.events: list[SafetyEvent] = []
        self._chains = {r: self._leader_chain(r) for r in self.robots}
        if leader_chain == "direct":
            self._chains = {r: chain[:1] for r, chain in self._chains.items()}
        self._robot_chains = list(self._chains.items())
        """(robot, the leaders whose stale pose stops it) in formation order."""
        self._max_wheel_step = limits.wheel_accel_max * h
        self._leader = {r: graph.leader_of[r] for r in self.robots}
        self._wheels = {r: (g, g.wheel_radius, g.wheel_speed_max, g.half_base) for r, g in self.geometry.items()}
        """Per robot: its geometry and (r [m], wheel speed limit [rad/s], b/2 [m]), looked up once."""
        fence = limits.geofence
        self._fence = fence if fence is not None else ((-math.inf, math.inf), (-math.inf, math.inf))
        self.poses = PoseGate(
            graph.order, h, limits.stale_pose_s, limits.max_body_speed_mps, limits.max_body_turn_rate_rad_s,
            limits.resume_samples, limits.offset_window_s,
        )

    def _leader_chain(self, name: str) -> list[str]:
        chain, node = [], self.graph.leader_of[name]
        while node is not None:
            chain.append(node)
            node = self.graph.leader_of[node]
        return chain

    def drain_events(self) -> list[SafetyEvent]:
        """Events since the previous call (the daemon logs and records them)."""
        out, self.events = self.events, []
        return out

    def ingest(self, frame: PoseFrame | None, tick: int, now: float) -> dict[str, Pose]:
        """Check the frame's samples per body; return every robot's pose fresh at ``now`` [s]."""
        poses = self.poses
        fresh = poses.ingest(frame, now)
        if poses.first_seen:
            for body, key in poses.first_seen:
                self.events.append(SafetyEvent(tick, now, "reject", body, key))
            poses.first_seen.clear()
        return fresh

    def estop(self, tick: int, now: float, reason: str) -> None:
        """Latch the e-stop for every robot."""
        if self.state.estop_reason is None:
            self.events.append(SafetyEvent(tick, now, "estop", None, reason))
        self.state.estop_reason = reason
        for latched in self.state.latched.values():
            latched.add(ESTOP)

    def clear(self, tick: int, now: float, reason: str = "cleared") -> None:
        """Clear every latched stop (e-stop, geofence, minimum distance, manual-resume stops)."""
        self.events.append(SafetyEvent(tick, now, "clear", None, reason))
        self.state.estop_reason = None
        for latched in self.state.latched.values():
            latched.clear()

    @property
    def estopped(self) -> bool:
        return self.state.estop_reason is not None

    def _conditions(
        self, fresh: Mapping[str, Pose], results: Mapping[str, RobotResult], link_up: Mapping[str, bool]
    ) -> dict[str, set[str]]:
        """Reasons to stop, per robot that has any."""
        lim = self.limits
        reasons: dict[str, set[str]] = {}
        fence = lim.geofence
        (x_lo, x_hi), (y_lo, y_hi) = self._fence
        chains = self._chains
        for name, chain in self._robot_chains:
            pose = fresh.get(name)
            res = results.get(name)
            if (
                pose is not None
                and res is not None
                and res.output.status == STATUS_OK
                and link_up.get(name, False)
                and x_lo <= pose.x <= x_hi
                and y_lo <= pose.y <= y_hi
            ):
                for leader in chain:
                    if leader not in fresh:
                        break
                else:
                    continue  # the common case: nothing to stop for
            found = reasons[name] = set()
            if pose is None:
                found.add(STALE)
            elif fence is not None and not (x_lo <= pose.x <= x_hi and y_lo <= pose.y <= y_hi):
                found.add(GEOFENCE)
            for leader in chain:
                if leader not in fresh:
                    found.add(STALE_LEADER)
                    break
            if not link_up.get(name, False):
                found.add(LINK_DOWN)
            if res is None:
                found.add(NO_OUTPUT)
            elif res.output.status == STATUS_SINGULAR:
                found.add(SINGULAR)
            elif res.output.status == STATUS_OUT_OF_VIEW and lim.stop_on_out_of_view:
                found.add(OUT_OF_VIEW)
            if not found:
                del reasons[name]
        d_min = lim.min_distance_m
        if len(fresh) > 1 and d_min > 0.0:
            # pairs with |Δx| < d, |Δy| < d and distance < d: a sweep along x over the bodies sorted
            # by x (b after a: x_b − x_a = |Δx| exactly, and it only grows along the sweep)
            located = []
            for a, p in fresh.items():
                located.append((p.x, p.y, a))
            located.sort()
            n = len(located)
            for i in range(n - 1):
                xa, ya, a = located[i]
                for j in range(i + 1, n):
                    xb, yb, b = located[j]
                    dx = xb - xa
                    if dx >= d_min:
                        break
                    dy = ya - yb
                    if abs(dy) < d_min and math.hypot(dx, dy) < d_min:
                        if a in chains:
                            reasons.setdefault(a, set()).add(MIN_DISTANCE)
                        if b in chains:
                            reasons.setdefault(b, set()).add(MIN_DISTANCE)
        return reasons

    def decide(
        self,
        tick: int,
        now: float,
        fresh: Mapping[str, Pose],
        results: Mapping[str, RobotResult],
        link_up: Mapping[str, bool],
        extra_stops: Mapping[str, str] | None = None,
    ) -> dict[str, Vector2]:
        """Applied command (v [m/s], ω [rad/s]) per robot; (0, 0) for every stopped robot.

        ``extra_stops``: robot → reason for stops decided outside (a leader agent lost, the
        experiment not started); they hold while given and do not latch.
        """
        st, lim = self.state, self.limits
        conditions = self._conditions(fresh, results, link_up)
        if extra_stops:
            for name, reason in extra_stops.items():
                if name in st.latched:
                    conditions.setdefault(name, set()).add(reason)
        all_latched, stopped, limit = st.latched, st.stopped, self._limit
        applied: dict[str, Vector2] = {}
        if not conditions and not stopped and not any(all_latched.values()):  # nothing to stop, hold or resume
            for name in self.robots:
                applied[name] = limit(name, results[name].command)
            return applied
        manual = lim.resume == "manual"
        halted: set[str] = set()  # robots with a stop reason this tick (their followers stop)
        leader_of = self._leader
        for name in self.robots:
            latched = all_latched[name]
            now_reasons = conditions.get(name)
            if halted and leader_of[name] in halted:
                if now_reasons is None:
                    now_reasons = conditions[name] = set()
                now_reasons.add(LEADER_STOPPED)
            if now_reasons is None and not latched:
                if name not in stopped:
                    applied[name] = limit(name, results[name].command)
                    continue
                active: frozenset[str] = frozenset()
            else:
                now_reasons = now_reasons or set()
                for reason in now_reasons:
                    if manual or reason in LATCHING:
                        latched.add(reason)
                active = frozenset(now_reasons | latched)
            was = st.stopped.get(name)
            if active:
                halted.add(name)
                st.clear_since.pop(name, None)
                if was != active:
                    new = sorted(active - (was or frozenset()))
                    if new:
                        self.events.append(SafetyEvent(tick, now, "stop", name, ", ".join(new)))
                    st.stopped[name] = active
                applied[name] = (0.0, 0.0)
                st.last_wheels[name] = (0.0, 0.0)
                continue
            if was is not None:
                since = st.clear_since.setdefault(name, now)
                if now - since < lim.resume_hold_s - 1e-12:
                    applied[name] = (0.0, 0.0)
                    st.last_wheels[name] = (0.0, 0.0)
                    continue
                del st.stopped[name]
                st.clear_since.pop(name, None)
                self.events.append(SafetyEvent(tick, now, "resume", name, "all clear"))
            applied[name] = self._limit(name, results[name].command)
        return applied

    def _limit(self, name: str, command: Vector2) -> Vector2:
        """Wheel-speed limit (keeping direction) and wheel-acceleration limit [rad/s²]."""
        geom, r, w_max, half_base = self._wheels[name]
        v, omega = command
        half = half_base * omega
        w_r, w_l = (v + half) / r, (v - half) / r
        changed = False
        peak = (abs(v) + abs(half)) / r
        if peak > w_max:
            scale = w_max / peak
            w_r, w_l = w_r * scale, w_l * scale
            changed = True
        last_wheels = self.state.last_wheels
        prev_r, prev_l = last_wheels[name]
        max_step = self._max_wheel_step
        dr, dl = w_r - prev_r, w_l - prev_l
        step_r, step_l = abs(dr), abs(dl)
        big = step_r if step_r > step_l else step_l
        if big > max_step:
            scale = max_step / big
            w_r, w_l = prev_r + dr * scale, prev_l + dl * scale
            changed = True
        last_wheels[name] = (w_r, w_l)
        return geom.from_wheels(w_r, w_l) if changed else command

    def stopped_robots(self) -> dict[str, frozenset[str]]:
        """Robots currently stopped, with their reasons."""
        return dict(self.state.stopped)

    def holding_robots(self) -> frozenset[str]:
        """Robots in their resume hold after the last decide: no stop reason left, commanded
        (0, 0) until ``resume_hold_s`` of all clear (:meth:`stopped_robots` lists them too)."""
        return frozenset(self.state.clear_since)

    def rejection_counts(self) -> dict[str, int]:
        """Rejected pose samples by ``<body>.<cause>`` (``unknown_body`` alone): running totals."""
        return dict(self.poses.counts)

    def fault_counts(self) -> dict[str, int]:
        """The ``fault_counts`` contract of :mod:`labctl.runtime.ports`: the rejection counts."""
        return dict(self.poses.counts)
