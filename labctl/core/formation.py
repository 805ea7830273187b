"""Formation graph (who follows whom) and the formation controller of one tick.

The graph is a rooted tree: exactly one leader tracks a trajectory; every other robot
names the robot it follows. Chains and trees of any depth and size are allowed.
"""

from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Union

from labctl.core.control import (
    ControlOutput,
    FollowerADRC,
    FollowerPI,
    LeaderADRC,
    LeaderPI,
    WheelGeometry,
    follower_error,
    leader_error,
    saturate_wheels,
)
from labctl.core.kinematics import TWO_PI, PairMeasurement, Pose, Vector2
from labctl.core.references import FormationSchedule, Trajectory
from labctl.errors import ConfigurationError

_new = tuple.__new__
"""``_new(RobotResult, (…))``: a NamedTuple made without its generated ``__new__`` (the hot path)."""


class FormationGraph:
    """Validated leader/follower tree. ``leader_of[name]`` is None for the single root leader."""

    def __init__(self, leader_of: Mapping[str, str | None]) -> None:
        roots = [name for name, leader in leader_of.items() if leader is None]
        if len(roots) != 1:
            raise ConfigurationError(
                f"a formation needs exactly one leader (a robot that follows nobody), got {len(roots)}: {roots}"
            )
        for name, leader in leader_of.items():
            if leader is not None and leader not in leader_of:
                raise ConfigurationError(f"robot {name!r} follows {leader!r}, which is not a robot of the formation")
            if leader == name:
                raise ConfigurationError(f"robot {name!r} follows itself")
        self.leader_of = dict(leader_of)
        self.root = roots[0]
        self.order = self._topological_order()

    def _topological_order(self) -> list[str]:
        children: dict[str, list[str]] = {name: [] for name in self.leader_of}
        for name, leader in self.leader_of.items():
            if leader is not None:
                children[leader].append(name)
        order, frontier = [], [self.root]
        while frontier:
            node = frontier.pop(0)
            order.append(node)
            frontier.extend(children[node])
        if len(order) != len(self.leader_of):
            cyclic = sorted(set(self.leader_of) - set(order))
            raise ConfigurationError(f"formation has a cycle: robots {cyclic} never reach the leader {self.root!r}")
        self.children = children
        return order

    def descendants(self, name: str) -> list[str]:
        """Every robot that follows ``name`` directly or through others."""
        out, frontier = [], list(self.children[name])
        while frontier:
            node = frontier.pop(0)
            out.append(node)
            frontier.extend(self.children[node])
        return out

    def followers(self) -> list[str]:
        return [n for n in self.order if n != self.root]


LeaderLaw = Union[LeaderADRC, LeaderPI]
FollowerLaw = Union[FollowerADRC, FollowerPI]


class RobotResult(NamedTuple):
    """One robot's tick: raw controller output and the saturated command (v [m/s], ω [rad/s])."""

    output: ControlOutput
    command: Vector2
    saturated: bool
    measurement: Vector2


class FormationController:
    """All robots' controllers for one tick, pure: ``compute`` then ``update`` with the applied commands.

    State is a dict robot name → controller state (immutable tuples); a robot's state
    is created on its first measurement.
    """

    def __init__(
        self,
        graph: FormationGraph,
        trajectory: Trajectory,
        schedules: Mapping[str, FormationSchedule],
        leader_law: LeaderLaw,
        follower_laws: Mapping[str, FollowerLaw],
        geometry: Mapping[str, WheelGeometry],
        l: float,
    ) -> None:
        missing = [n for n in graph.followers() if n not in follower_laws or n not in schedules]
        if missing:
            raise ConfigurationError(f"followers without a law or formation schedule: {missing}")
        self.graph = graph
        self.trajectory = trajectory
        self.schedules = dict(schedules)
        self.leader_law = leader_law
        self.follower_laws = dict(follower_laws)
        self.geometry = dict(geometry)
        self.l = l
        self._laws: dict[str, LeaderLaw | FollowerLaw] = {graph.root: leader_law, **self.follower_laws}
        # per follower, in graph order: what one tick needs, looked up once
        self._followers = [
            (name, graph.leader_of[name], self.follower_laws[name], self.schedules[name], self.geometry[name])
            for name in graph.order[1:]
        ]

    def compute(
        self,
        state: Mapping[str, object],
        t: float,
        poses: Mapping[str, Pose],
        pair_measurements: Mapping[str, PairMeasurement] | None = None,
        only: set[str] | None = None,
    ) -> tuple[Mapping[str, object], dict[str, RobotResult]]:
        """Commands at control time t [s] for every robot that has what its law needs.

        The leader needs its pose [m, rad]. A follower needs η = (d, α) to its leader: taken
        from ``pair_measurements`` when given (an onboard sensor), else from both poses
        (eq. 3). ``only`` restricts the computation to those robots (an agent computes its own).
        Returns the state and each robot's result; the state is a new dict when a robot was
        initialised this tick, else the mapping passed in (which is never modified).
        """
        new_state = state
        results: dict[str, RobotResult] = {}
        l = self.l
        cos, sin = math.cos, math.sin
        atan2, hypot = math.atan2, math.hypot
        pi, two_pi = math.pi, TWO_PI
        root = self.graph.root
        leader_pose = poses.get(root)
        if leader_pose is not None and (only is None or root in only):
            ref = self.trajectory.point(t)
            law = self.leader_law
            x = state.get(root)
            if x is None:
                new_state = dict(state)
                x = new_state[root] = law.initial_state(leader_error(leader_pose, ref, l))
            out = law.compute(x, leader_pose, ref)
            x_n, y_n, theta_n = leader_pose
            chi = (x_n + l * cos(theta_n), y_n + l * sin(theta_n))  # the front point χ_n (section 2.1)
            results[root] = _result(out, chi, self.geometry[root])
        for name, leader, law, schedule, geometry in self._followers:
            if only is not None and name not in only:
                continue
            eta = None if pair_measurements is None else pair_measurements.get(name)
            if eta is None:
                p_i = poses.get(name)
                p_j = poses.get(leader)
                if p_i is None or p_j is None:
                    continue
                # eq. (3) from the two front points; α wrapped as kinematics.wrap_angle
                x_i, y_i, theta_i = p_i
                x_j, y_j, theta_j = p_j
                dx = (x_j + l * cos(theta_j)) - (x_i + l * cos(theta_i))
                dy = (y_j + l * sin(theta_j)) - (y_i + l * sin(theta_i))
                d, alpha = hypot(dx, dy), (theta_i - atan2(dy, dx) + pi) % two_pi - pi
                eta = _new(PairMeasurement, (d, alpha))
            else:
                d, alpha = eta
            eta_ref = schedule.reference(t)
            x = state.get(name)
            if x is None:
                if new_state is state:
                    new_state = dict(state)
                x = new_state[name] = law.initial_state(follower_error(eta, eta_ref), (eta_ref.d, eta_ref.alpha))
            out = law.compute(x, eta, eta_ref)
            results[name] = _result(out, (d, alpha), geometry)
        return new_state, results

    def update(
        self, state: Mapping[str, object], results: Mapping[str, RobotResult], applied: Mapping[str, Vector2]
    ) -> dict[str, object]:
        """Advance every computed robot's observer/integrator with the command actually applied.

        Returns a new mapping; the one passed in is not modified.
        """
        new_state = dict(state)
        laws = self._laws
        get = applied.get
        stop = (0.0, 0.0)
        for name, res in results.items():
            new_state[name] = laws[name].update(state[name], res.output, get(name, stop))
        return new_state


def _result(out: ControlOutput, measurement: Vector2, geometry: WheelGeometry) -> RobotResult:
    """The robot's result with its command saturated to the wheel-speed limit."""
    command, saturated = saturate_wheels(out.u, geometry)
    return _new(RobotResult, (out, command, saturated, measurement))
