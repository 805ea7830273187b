"""Chains and trees of N robots as profiles, and random tick inputs, for the array-tick tests and
benchmarks/bench_tick_scale.py (the formation profile generators of labctl.sim are another part's)."""

from __future__ import annotations

import math

import numpy as np
import yaml

from labctl.core.kinematics import Pose
from labctl.profile import Profile, parse_profile
from labctl.runtime.ports import PoseFrame
from tests.conftest import PROFILES


def formation_profile(
    n: int,
    kind: str = "chain",
    seed: int = 0,
    controller: str = "adrc",
    d: float = 0.25,
    alpha_max: float = 1.4,
    step_s: float = 0.5,
    **overrides,
) -> Profile:
    """paper-exp1's settings with N robots: a chain (each follows the previous) or a random tree;
    followers keep d [m] at α uniform in ±alpha_max [rad], then 1.2 d at −α from τ = step_s [s]."""
    data = yaml.safe_load((PROFILES / "paper-exp1-adrc.yaml").read_text())
    rng = np.random.default_rng(seed)
    robots = [dict(data["robots"][0], name="R0", initial_pose=[0.0, 0.0, 0.0])]
    for i in range(1, n):
        parent = i - 1 if kind == "chain" else int(rng.integers(0, i))
        alpha = float(rng.uniform(-alpha_max, alpha_max))
        robots.append(
            {
                "name": f"R{i}",
                "follows": f"R{parent}",
                "formation": [{"from_s": 0.0, "d": d, "alpha": alpha}, {"from_s": step_s, "d": 1.2 * d, "alpha": -alpha}],
                "initial_pose": [0.3 * i, 0.0, 0.0],
            }
        )
    data.update(name=f"{kind}-{n}", robots=robots, controller=controller, duration_s=1.0)
    data.update(overrides)
    return parse_profile(data, data["name"])


def formation_poses(profile: Profile, rng: np.random.Generator, spread: float = 0.02) -> np.ndarray:
    """Poses (N, 3) near each follower's first set-point, in graph order: a formation that holds."""
    graph = profile.graph()
    index = {name: i for i, name in enumerate(graph.order)}
    schedules = profile.schedules()
    l = profile.geometry.front_point_l
    xyt = np.zeros((len(graph.order), 3))
    xyt[0] = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi))
    for name in graph.order[1:]:
        j = index[graph.leader_of[name]]
        ref = schedules[name].reference(0.0)
        theta = rng.uniform(-math.pi, math.pi)
        # front point of the leader at distance d along the heading θ − α from the follower's front point
        cx = xyt[j, 0] + l * math.cos(xyt[j, 2]) - ref.d * math.cos(theta - ref.alpha)
        cy = xyt[j, 1] + l * math.sin(xyt[j, 2]) - ref.d * math.sin(theta - ref.alpha)
        xyt[index[name]] = (cx - l * math.cos(theta), cy - l * math.sin(theta), theta)
    return xyt + rng.normal(0.0, spread, xyt.shape)


def lattice_poses(profile: Profile, spacing: float) -> np.ndarray:
    """Poses (N, 3) in graph order on a lattice: depth k of the tree at x = −k·spacing, the robots of
    a depth side by side in y; each follower faces its leader (α ≈ 0). No two robots closer than
    ``spacing`` [m]: nothing stops for minimum distance."""
    graph = profile.graph()
    index = {name: i for i, name in enumerate(graph.order)}
    xyt = np.zeros((len(graph.order), 3))
    depth = {graph.root: 0}
    width: dict[int, int] = {}
    for name in graph.order:
        leader = graph.leader_of[name]
        k = depth[name] = 0 if leader is None else depth[leader] + 1
        rank = width.get(k, 0)
        width[k] = rank + 1
        i = index[name]
        xyt[i, 0], xyt[i, 1] = -k * spacing, rank * spacing
        if leader is not None:
            j = index[leader]
            xyt[i, 2] = math.atan2(xyt[j, 1] - xyt[i, 1], xyt[j, 0] - xyt[i, 0])
    return xyt


def frame_of(names: list[str], xyt: np.ndarray, k: int, t: float, drop: np.ndarray | None = None) -> PoseFrame:
    """A pose frame of every body not dropped, captured and received at t [s]."""
    poses = {
        name: Pose(float(p[0]), float(p[1]), float(p[2]))
        for i, (name, p) in enumerate(zip(names, xyt))
        if drop is None or not drop[i]
    }
    return PoseFrame(k, t, poses, capture_time=t)
