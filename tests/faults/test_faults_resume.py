"""Resume after a stop does not surge (issue 10 point 4).

The daemon runs paper-exp1-adrc on the simulated lab (sim pose source and links, the
``labctl run`` path) on a virtual clock. At t = 10 s a robot is stopped for 5 s — every robot
by the e-stop (requested and cleared the way the keyboard and the bus request it), the
leader R3 by its pose going missing from the pose source or by its link reporting down, the
middle robot R2 by its link — and the robots below it stop with it (R2 follows R3, R1
follows R2); the formation's reference clock waits. After the stop clears, on every tick the
wheel-speed change of every robot stays within ``wheel_accel_max``·h, and the errors are
back within 1.5× their steady band (max |e| over 5-10 s) within 4 s (measured after the
e-stop: R3 1.3 s, R2 2.3 s, R1 2.9 s; before the reference clock paused, R3 came back 0.46 m
behind its reference, and R2 0.46 m off after its own link stop).
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.runtime.ports import LinkHealth
from labctl.runtime.safety import LEADER_STOPPED
from tests.conftest import load

H = 0.005
STOP_AT, STOP_FOR = 10.0, 5.0
K0, K1 = round(STOP_AT / H), round((STOP_AT + STOP_FOR) / H)


class WithoutLeaderPose:
    """The pose source, with the leader's pose missing from every frame between K0 and K1."""

    def __init__(self, source, leader: str) -> None:
        self.source, self.leader, self.name, self.k = source, leader, source.name, 0

    def on_tick(self, k: int) -> None:
        self.k = k
        self.source.on_tick(k)

    def latest(self):
        frame = self.source.latest()
        if frame is None or not K0 <= self.k < K1:
            return frame
        return frame._replace(poses={b: p for b, p in frame.poses.items() if b != self.leader})

    def __getattr__(self, name):
        return getattr(self.source, name)


class DownBetween:
    """A link that reports down between K0 and K1 (the daemon then only sends stops)."""

    def __init__(self, link) -> None:
        self.link, self.robot, self.k = link, link.robot, 0

    def on_tick(self, k: int) -> None:
        self.k = k

    def health(self) -> LinkHealth:
        health = self.link.health()
        return health._replace(up=False, detail="link down (test)") if K0 <= self.k < K1 else health

    def __getattr__(self, name):
        return getattr(self.link, name)


def _run(cause: str, robot: str | None):
    profile = load("paper-exp1-adrc", duration_s=STOP_AT + STOP_FOR + 5.0)
    clock = VirtualClock()
    source, links, context = build_drivers(profile, clock)
    daemon_ref: list[Daemon] = []

    def estop_hook(k: int) -> None:
        if k == K0:
            daemon_ref[0].estop("operator (test)")
        elif k == K1:
            daemon_ref[0].clear_estop("operator (test)")

    hooks = []
    if cause == "estop":
        hooks.append(estop_hook)
    elif cause == "stale_pose":
        source = WithoutLeaderPose(source, robot)
    else:
        links[robot] = DownBetween(links[robot])
    daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, tick_hooks=hooks, context=context)
    daemon_ref.append(daemon)
    outcome = asyncio.run(daemon.run())
    assert outcome.exit_code == EXIT_OK, outcome.reason
    return profile, outcome


@pytest.mark.parametrize("cause, robot", [("estop", None), ("stale_pose", "R3"), ("link_down", "R3"), ("link_down", "R2")])
def test_after_a_stop_the_formation_resumes_without_a_surge(cause, robot):
    profile, outcome = _run(cause, robot)
    log = outcome.log
    t = log.t
    names = log.names
    graph = profile.graph()
    stops = {e.robot: e.reason for e in outcome.events if e.kind == "stop" and e.tick >= K0 and e.robot}
    below = names if robot is None else [robot, *graph.descendants(robot)]
    assert set(stops) == set(below)
    assert all(LEADER_STOPPED in stops[r] for r in below if r != (robot or graph.root))

    limit = profile.safety.wheel_accel_max * H
    geometry = profile.geometry.wheels()
    resumed = min(e.tick for e in outcome.events if e.kind == "resume" and e.tick >= K0)
    for i, name in enumerate(names):
        v, omega = log.command[:, i, 0], log.command[:, i, 1]
        w_r = (v + geometry.half_base * omega) / geometry.wheel_radius
        w_l = (v - geometry.half_base * omega) / geometry.wheel_radius
        after = slice(resumed, None)
        step = np.maximum(np.abs(np.diff(w_r[after])), np.abs(np.diff(w_l[after])))
        assert np.all(step <= limit + 1e-9), (name, float(step.max()))

        e = np.abs(log.error[:, i, :])
        band = 1.5 * e[(t >= 5.0) & (t < STOP_AT)].max(axis=0)
        window = (t >= STOP_AT + STOP_FOR) & (t < STOP_AT + STOP_FOR + 5.0)  # before the α* step at τ = 15 s
        over = np.nonzero(np.any(e > band, axis=1) & window)[0]
        back_s = t[over[-1]] - (STOP_AT + STOP_FOR) if len(over) else 0.0
        print(f"{cause} {robot} {name}: after the stop max|e| {np.nanmax(e[window], axis=0)}, back in 1.5x band after {back_s:.2f} s")
        assert back_s < 4.0, (name, back_s)
    after = t >= STOP_AT + STOP_FOR
    assert all(np.nanmax(np.abs(log.error[after, i, 0])) < 0.05 for i in range(len(names)))  # was 0.46 m
