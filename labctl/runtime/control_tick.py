"""The one tick shared by ``labctl sim``, ``labctl run`` and replay: pure, no I/O, no clock.

Tick k at control time t = k·h [s]: the newest pose frame goes through the safety
supervisor's checks, every controller computes, the supervisor decides the applied
commands, observers and integrators advance with what was applied. The same inputs always
give the same outputs.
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
    """Result of one tick: fresh poses used, controller results, applied commands, events."""

    tick: int
    time_s: float
    fresh: Mapping[str, Pose]
    results: Mapping[str, RobotResult]
    applied: Mapping[str, Vector2]
    events: list[SafetyEvent]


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
        fresh = self.supervisor.ingest(frame, k, now)
        self.state, results = self.controller.compute(self.state, t, fresh, only=self.controlled)
        applied = self.supervisor.decide(k, now, fresh, results, link_up, extra_stops)
        self.state = self.controller.update(self.state, results, applied)
        return TickOutput(k, t, fresh, results, applied, self.supervisor.drain_events())

    def command(self, name: str, k: int, applied: Vector2) -> RobotCommand:
        """The wire-level command for one robot: (v, ω) and wheel speeds [rad/s]."""
        w_r, w_l = self.controller.geometry[name].to_wheels(*applied)
        return RobotCommand(k, k * self.h, applied[0], applied[1], w_r, w_l, stop=applied == (0.0, 0.0))
