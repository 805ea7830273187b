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
from labctl.core.kinematics import PairMeasurement, Pose, Vector2, wrap_angle
from labctl.core.references import FormationSchedule, Trajectory
from labctl.errors import ConfigurationError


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

    def compute(
        self,
        state: Mapping[str, object],
        t: float,
        poses: Mapping[str, Pose],
        pair_measurements: Mapping[str, PairMeasurement] | None = None,
        only: set[str] | None = None,
    ) -> tuple[dict[str, object], dict[str, RobotResult]]:
        """Commands at control time t [s] for every robot that has what its law needs.

        The leader needs its pose [m, rad]. A follower needs η = (d, α) to its leader: taken
        from ``pair_measurements`` when given (an onboard sensor), else from both poses
        (eq. 3). ``only`` restricts the computation to those robots (an agent computes its own).
        Returns the state (with newly initialised robots) and each robot's result.
        """
        state = dict(state)
        results: dict[str, RobotResult] = {}
        l = self.l
        cos, sin = math.cos, math.sin
        chis = {name: (p.x + l * cos(p.theta), p.y + l * sin(p.theta)) for name, p in poses.items()}
        root = self.graph.root
        if root in poses and (only is None or root in only):
            ref = self.trajectory.point(t)
            law = self.leader_law
            if root not in state:
                state[root] = law.initial_state(leader_error(poses[root], ref, l))
            out = law.compute(state[root], poses[root], ref)
            results[root] = self._finish(root, out, chis[root])
        leader_of = self.graph.leader_of
        given = pair_measurements or {}
        for name in self.graph.order[1:]:
            if only is not None and name not in only:
                continue
            eta = given.get(name)
            if eta is None:
                leader = leader_of[name]
                if name not in chis or leader not in chis:
                    continue
                ci, cj = chis[name], chis[leader]
                dx, dy = cj[0] - ci[0], cj[1] - ci[1]
                eta = PairMeasurement(math.hypot(dx, dy), wrap_angle(poses[name].theta - math.atan2(dy, dx)))
            eta_ref = self.schedules[name].reference(t)
            law = self.follower_laws[name]
            if name not in state:
                state[name] = law.initial_state(follower_error(eta, eta_ref), (eta_ref.d, eta_ref.alpha))
            out = law.compute(state[name], eta, eta_ref)
            results[name] = self._finish(name, out, eta)
        return state, results

    def _finish(self, name: str, out: ControlOutput, measurement: Vector2) -> RobotResult:
        command, saturated = saturate_wheels(out.u, self.geometry[name])
        return RobotResult(out, command, saturated, (measurement[0], measurement[1]))

    def update(
        self, state: Mapping[str, object], results: Mapping[str, RobotResult], applied: Mapping[str, Vector2]
    ) -> dict[str, object]:
        """Advance every computed robot's observer/integrator with the command actually applied.

        Returns a new mapping; the one passed in is not modified.
        """
        new_state = dict(state)
        root, laws, leader_law = self.graph.root, self.follower_laws, self.leader_law
        for name, res in results.items():
            law = leader_law if name == root else laws[name]
            new_state[name] = law.update(state[name], res.output, applied.get(name, (0.0, 0.0)))
        return new_state
