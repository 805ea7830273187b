"""The one tick shared by ``labctl sim``, ``labctl run`` and replay: pure, no I/O, no clock.

Tick k at control time t = k·h [s]: the newest pose frame goes through the safety
supervisor's checks, every controller computes, the supervisor decides the applied
commands, observers and integrators advance with what was applied. The same inputs always
give the same outputs.

Reference clock: the formation waits for its stopped robots. The references (the leader's
trajectory χ*(τ), the followers' formation schedules η*(τ)) are evaluated at the reference
time τ [s], not at t. τ advances with t only while no robot this tick commands is stopped:
from tick k to the next tick k', τ grows by (k' − k)·h when no robot was stopped on tick k
(for any reason, resume hold included) and stays put otherwise. A stopped leader's reference
therefore waits where the leader stopped; when a follower stops, the leader's reference
halts and the leader comes to rest on it under its own control law (not a hard stop) while
the follower's own followers stop. When everything resumes, τ picks up where it paused: no
reference has run away for anyone to chase, and every schedule keeps its relation to the
leader's path (the α* step at τ = 15 s of the paper's experiments comes 15 s of motion after
the start, however long the stops). In a run without stops τ = t exactly (bit for bit); τ is
a function of the recorded inputs, so replay reproduces it. An agent (one robot) keeps its
own τ, paused while its own robot is stopped; agents do not share τ.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple

import numpy as np

from labctl.build import build_formation_controller
from labctl.core.formation import RobotResult
from labctl.core.formation_array import ArrayFormationController, array_unsupported
from labctl.core.kinematics import Pose, Vector2
from labctl.profile import Profile
from labctl.runtime.ports import PoseFrame, RobotCommand
from labctl.runtime.safety import SafetyEvent, SafetyLimits, SafetySupervisor
from labctl.runtime.safety_array import ArraySafetySupervisor
from labctl.runtime.tick_views import Applied, ControllerState, FreshPoses, Results

ARRAY_MIN_ROBOTS = 40
"""From this many robots on, ``path="auto"`` runs the array tick; below it the scalar tick is faster
(measured crossover: 40-50 robots, chains and trees alike, the two within the noise at 40;
benchmarks/bench_tick_scale.py)."""
PATHS = ("auto", "scalar", "array")
_new = tuple.__new__
"""``_new(TickOutput, (…))``: the NamedTuple without its generated ``__new__`` (every tick)."""


class TickOutput(NamedTuple):
    """Result of one tick: fresh poses used, controller results, applied commands, events;
    ref_time_s: the reference time τ [s] the controllers used; stopped: robots the supervisor
    holds stopped after this tick (resume hold included), with the reasons of their stop."""

    tick: int
    time_s: float
    fresh: Mapping[str, Pose]
    results: Mapping[str, RobotResult]
    applied: Mapping[str, Vector2]
    events: list[SafetyEvent]
    ref_time_s: float | None = None
    stopped: Mapping[str, frozenset[str]] = {}


def safety_limits(profile: Profile) -> SafetyLimits:
    """The supervisor's limits from the profile's ``safety`` section."""
    s = profile.safety
    return SafetyLimits(
        stale_pose_s=s.stale_pose_s,
        max_body_speed_mps=s.max_body_speed_mps,
        max_body_turn_rate_rad_s=s.max_body_turn_rate_rad_s,
        wheel_accel_max=s.wheel_accel_max,
        geofence=(tuple(s.geofence.x), tuple(s.geofence.y)) if s.geofence is not None else None,
        min_distance_m=s.min_distance_m,
        stop_on_out_of_view=s.stop_on_out_of_view,
        resume=s.resume,
        resume_hold_s=s.resume_hold_s,
    )


def choose_path(path: str, n_robots: int, unsupported: str | None) -> str:
    """'scalar' or 'array' for ``path`` ('auto' picks by size; a law the array path lacks → scalar)."""
    if path not in PATHS:
        raise ValueError(f"tick path {path!r}: expected one of {PATHS}")
    if path == "scalar" or unsupported is not None:
        return "scalar"
    if path == "array":
        return "array"
    return "array" if n_robots >= ARRAY_MIN_ROBOTS else "scalar"


class ControlTick:
    """Formation controller + safety supervisor for one profile.

    Two implementations of the same equations: the scalar tick (per robot, Python floats) and
    the array tick (numpy over all robots, :mod:`labctl.core.formation_array`,
    :mod:`labctl.runtime.safety_array`); ``path`` picks one ('auto': by size,
    :data:`ARRAY_MIN_ROBOTS`; a control-law option the array path does not implement always
    runs scalar — ``array_unsupported`` says which). ``self.path`` is the one in use.
    """

    def __init__(
        self, profile: Profile, controlled: list[str] | None = None, leader_chain: str = "full", path: str = "auto"
    ) -> None:
        """``controlled``: robots this tick computes and commands (default: all — the central
        daemon; an agent controls one)."""
        self.profile = profile
        self.h = profile.tick_s
        self.controller = build_formation_controller(profile)
        self.graph = self.controller.graph
        self.controlled = None if controlled is None else set(controlled)
        n_controlled = len(self.graph.order) if controlled is None else len(self.controlled)  # type: ignore[arg-type]
        self.path = choose_path(path, n_controlled, array_unsupported(self.controller))
        limits = safety_limits(profile)
        if self.path == "array":
            self.array_controller = ArrayFormationController(self.controller, self.controlled)
            self.supervisor = ArraySafetySupervisor(  # type: ignore[assignment]
                limits, self.graph, self.controller.geometry, self.h, controlled, leader_chain
            )
            sup = self.supervisor
            self._views = (sup.names, sup.index)
            self._state_view = ControllerState(sup.names, sup.index, self.array_controller)
        else:
            self.supervisor = SafetySupervisor(limits, self.graph, self.controller.geometry, self.h, controlled, leader_chain)
        self._state: dict[str, object] = {}
        self._ref_ticks = 0
        self._last_k: int | None = None
        self._all_moved = False

    @property
    def state(self) -> Mapping[str, object]:
        """Controller state per robot with one (scalar form; on the array path a read-only view)."""
        return self._state_view if self.path == "array" else self._state

    @state.setter
    def state(self, value: dict[str, object]) -> None:
        if self.path == "array":
            raise ValueError("the array tick's controller state cannot be replaced")
        self._state = value

    def run(
        self,
        k: int,
        frame: PoseFrame | None,
        link_up: Mapping[str, bool],
        now: float | None = None,
        extra_stops: Mapping[str, str] | None = None,
    ) -> TickOutput:
        """Tick k. ``now`` [s] is the daemon clock for staleness (default: the control time k·h)."""
        t = k * self.h
        now = t if now is None else now
        last = self._last_k  # the reference clock: advance τ over the ticks since the last one
        if self._all_moved and last is not None and k > last:
            self._ref_ticks += k - last
        self._last_k = k
        tau = self._ref_ticks * self.h
        if self.path == "array":
            return self._run_array(k, t, tau, now, frame, link_up, extra_stops)
        sup = self.supervisor
        fresh = sup.ingest(frame, k, now)
        self._state, results = self.controller.compute(self._state, tau, fresh, only=self.controlled)
        applied = sup.decide(k, now, fresh, results, link_up, extra_stops)
        self._state = self.controller.update(self._state, results, applied)
        stopped = sup.state.stopped
        self._all_moved = not stopped
        return _new(TickOutput, (k, t, fresh, results, applied, sup.drain_events(), tau, dict(stopped) if stopped else {}))

    def _run_array(self, k, t, tau, now, frame, link_up, extra_stops) -> TickOutput:
        """The same tick over arrays; the output's mappings are views (see :mod:`.tick_views`)."""
        sup: ArraySafetySupervisor = self.supervisor  # type: ignore[assignment]
        ctrl = self.array_controller
        with np.errstate(all="ignore"):  # rows of robots without a measurement hold NaN/inf, unused
            fresh = sup.ingest(frame, k, now)
            gate = sup.poses
            x, y, theta = gate.x.copy(), gate.y.copy(), gate.theta.copy()
            out = ctrl.compute(tau, x, y, theta, fresh)
            v, w = sup.decide(k, now, fresh, x, y, out, link_up, extra_stops)
            ctrl.update(out, v, w)
        any_stopped = sup.state.any_stopped()
        self._all_moved = not any_stopped
        names, index = self._views
        return TickOutput(
            k, t, FreshPoses(names, index, fresh, x, y, theta, gate.order), Results(names, index, out),
            Applied(names, index, sup.controlled, v, w), sup.drain_events(), tau,
            sup.state.stopped if any_stopped else {},
        )

    def command(self, name: str, k: int, applied: Vector2) -> RobotCommand:
        """The wire-level command for one robot: (v, ω) and wheel speeds [rad/s]."""
        w_r, w_l = self.controller.geometry[name].to_wheels(*applied)
        return RobotCommand(k, k * self.h, applied[0], applied[1], w_r, w_l, stop=applied == (0.0, 0.0))
