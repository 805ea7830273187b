"""The daemon on the array tick (≥ ARRAY_MIN_ROBOTS robots), mock drivers, virtual clock: a body
that goes stale stops its robot and that robot's followers — their links get ``stop()`` — while
every other link keeps ``send()``, all resume after the hold; the same run on the scalar tick
gives the same stops and the same commands within 1e-12."""

from __future__ import annotations

import asyncio

from labctl.core.kinematics import Pose
from labctl.drivers.mock import RecordingLink, ScriptedPoseSource
from labctl.runtime import control_tick
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from tests.tick_formations import formation_profile, lattice_poses

N = 48
STALE = range(100, 200)


def _run(profile, victim: str):
    names = list(profile.graph().order)
    xyt = lattice_poses(profile, 0.5)
    poses = {n: Pose(*map(float, xyt[i])) for i, n in enumerate(names)}
    script = lambda k: {n: p for n, p in poses.items() if not (n == victim and k in STALE)}
    clock = VirtualClock()
    links = {name: RecordingLink(name) for name in names}
    daemon = Daemon(profile, clock, ScriptedPoseSource(script, clock), links)
    outcome = asyncio.run(daemon.run())
    return daemon, outcome, links


def _moving(link: RecordingLink, k: int) -> bool:
    cmd = next((c for c in link.commands if c.tick == k), None)
    return cmd is not None and not cmd.stop


def test_a_stale_body_on_the_array_tick_stops_its_subtree_and_only_it(monkeypatch):
    profile = formation_profile(N, "tree", seed=4, duration_s=2.0,
                                safety={"geofence": {"x": [-60.0, 60.0], "y": [-60.0, 60.0]}, "min_distance_m": 0.05})
    graph = profile.graph()
    victim = next(n for n in graph.order if graph.leader_of[n] == graph.root and any(graph.leader_of[m] == n for m in graph.order))
    subtree = {victim}
    for name in graph.order:  # preorder: a leader comes before its followers
        if graph.leader_of[name] in subtree:
            subtree.add(name)
    daemon, outcome, links = _run(profile, victim)
    assert daemon.tick.path == "array" and outcome.exit_code == EXIT_OK
    first = STALE.start + round(profile.safety.stale_pose_s / profile.tick_s) + 2
    hold = round(profile.safety.resume_hold_s / profile.tick_s)
    for k in (first, 150, 199):
        for name, link in links.items():
            assert _moving(link, k) == (name not in subtree), (k, name)
    for name in subtree:  # stopped through the link's stop(), not a zero send()
        assert any(first <= c.tick < STALE.stop for c in links[name].stops), name
    after = STALE.stop + hold + 3
    assert all(_moving(link, after) for link in links.values())
    assert len(subtree) > 1 and len(subtree) < N
    # the scalar tick, same run: the same commands, stop for stop
    monkeypatch.setattr(control_tick, "ARRAY_MIN_ROBOTS", 10**6)
    scalar, _, scalar_links = _run(profile, victim)
    assert scalar.tick.path == "scalar"
    for name in links:
        a, b = links[name].commands, scalar_links[name].commands
        assert [(c.tick, c.stop) for c in a] == [(c.tick, c.stop) for c in b], name
        assert all(abs(x.v - y.v) <= 1e-12 and abs(x.omega - y.omega) <= 1e-12 for x, y in zip(a, b)), name
