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

from labctl.build import build_formation_controller
from labctl.core.formation import RobotResult
from labctl.core.kinematics import Pose, Vector2
from labctl.profile import Profile
from labctl.runtime.ports import PoseFrame, RobotCommand
from labctl.runtime.safety import SafetyEvent, SafetyLimits, SafetySupervisor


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


class ControlTick:
    """Formation controller + safety supervisor for one profile."""

    def __init__(self, profile: Profile, controlled: list[str] | None = None, leader_chain: str = "full") -> None:
        """``controlled``: robots this tick computes and commands (default: all — the central
        daemon; an agent controls one)."""
        self.profile = profile
        self.h = profile.tick_s
        self.controller = build_formation_controller(profile)
        self.graph = self.controller.graph
        self.controlled = None if controlled is None else set(controlled)
        self.supervisor = SafetySupervisor(
            safety_limits(profile), self.graph, self.controller.geometry, self.h, controlled, leader_chain
        )
        self.state: dict[str, object] = {}
        self._ref_ticks = 0
        self._last_k: int | None = None
        self._all_moved = False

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
        sup = self.supervisor
        fresh = sup.ingest(frame, k, now)
        self.state, results = self.controller.compute(self.state, tau, fresh, only=self.controlled)
        applied = sup.decide(k, now, fresh, results, link_up, extra_stops)
        self.state = self.controller.update(self.state, results, applied)
        stopped = sup.state.stopped
        self._all_moved = not stopped
        return TickOutput(k, t, fresh, results, applied, sup.drain_events(), tau, dict(stopped) if stopped else {})

    def command(self, name: str, k: int, applied: Vector2) -> RobotCommand:
        """The wire-level command for one robot: (v, ω) and wheel speeds [rad/s]."""
        w_r, w_l = self.controller.geometry[name].to_wheels(*applied)
        return RobotCommand(k, k * self.h, applied[0], applied[1], w_r, w_l, stop=applied == (0.0, 0.0))
