"""Old poses over a real Zenoh session never move a robot (issue 10 point 3).

A publisher child process (its own Zenoh session, on 127.0.0.1 with scouting off) streams the
three robots' poses into the daemon's Zenoh pose source at 200 Hz, stamped on its own clock
(the host's monotonic clock + 1000 s, so nothing can line them up by accident). Body R2:

* 0-2.0 s fresh, moving 2 cm/s along +x (its x tells when a pose was captured);
* 2.0-2.5 s silent: R2 goes stale, R2 and its follower R1 stop;
* 2.5-3.5 s a delay line: at t it delivers the sample captured at t - 1 s, with that sample's
  counter and capture time — first samples already delivered once (counter going back),
  then samples never delivered but 1 s old;
* 3.5-6.5 s fresh again.

The daemon (real clock, recording links) must use none of the 1 s old poses on any tick,
count both causes, and resume R2 and R1 on the fresh data.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time

from labctl.drivers.mock import RecordingLink
from labctl.drivers.zenoh_bus.options import ZenohPoseSourceOptions
from labctl.drivers.zenoh_bus.pose_source import ZenohPoseSource

from labctl.runtime.clock import RealTimeClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.runtime.safety import LEADER_STOPPED
from tests.conftest import free_port, load, stop_processes

SENDER_OFFSET_S = 1000.0
SPEED = 0.02  # R2's speed along +x [m/s]
R2_X0 = 0.78  # R2's x at the publisher's start [m]

PUBLISHER = r"""
import sys, time
from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.session import open_session

endpoint, t0, offset, speed = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
poses = {"R3": (0.52, 0.12, -1.50), "R2": (0.78, 0.15, -1.65), "R1": (1.03, 0.16, -1.45)}
h = 0.005
session = open_session("peer", [], [endpoint], False, False)
pubs = {b: session.declare_publisher(codec.pose_key("lab", b)) for b in poses}

def put(body, t_capture):
    x, y, th = poses[body]
    if body == "R2":
        x += speed * max(t_capture - t0, 0.0)
    n = int(round((t_capture - t0) / h)) + 100000
    pubs[body].put(codec.encode_pose(n, x, y, th, t_capture + offset))

k = 0
while True:
    k = max(k, int((time.monotonic() - t0) / h))  # late (a busy machine): skip, never burst
    t = t0 + k * h
    time.sleep(max(t - time.monotonic(), 0.0))
    rel = t - t0
    if rel > 6.5:
        break
    put("R3", t)
    put("R1", t)
    if rel < 2.0 or rel >= 3.5:
        put("R2", t)
    elif rel >= 2.5:
        put("R2", t - 1.0)
    k += 1
session.close()
"""


class Collect:
    """Telemetry consumer keeping what each tick used."""

    name = "collect"
    queue_length = 100_000

    def __init__(self) -> None:
        self.ticks: list[tuple[float, object, object]] = []

    def consume(self, samples, dropped: int) -> None:
        for s in samples:
            self.ticks.append((s.now, s.out.fresh.get("R2"), s.out))

    def close(self) -> None:
        pass


def test_a_replayed_and_delayed_pose_track_over_zenoh_is_never_used():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    profile = load("paper-exp1-adrc", duration_s=6.0)
    links = {n: RecordingLink(n) for n in ("R1", "R2", "R3")}
    collect = Collect()
    t0 = time.monotonic() + 2.5  # the publisher's start: time to import and connect
    proc = subprocess.Popen(
        [sys.executable, "-c", PUBLISHER, endpoint, repr(t0), repr(SENDER_OFFSET_S), repr(SPEED)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        with RealTimeClock() as clock:
            options = ZenohPoseSourceOptions(listen=[endpoint], multicast_scouting=False, gossip_scouting=False)
            source = ZenohPoseSource(options, clock, {}, {"R1", "R2", "R3"})
            daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[collect])
            outcome = asyncio.run(daemon.run())
    finally:
        stop_processes([proc])
    assert outcome.exit_code == EXIT_OK, outcome.reason

    def phase(now: float) -> float:
        return now - t0

    old = []  # (time since the publisher's start [s], age of the R2 pose the tick used [s])
    for now, pose, _ in collect.ticks:
        if pose is not None:
            captured = t0 + (pose.x - R2_X0) / SPEED
            if now - captured > 0.5:
                old.append((phase(now), now - captured))
    assert old == [], f"{len(old)} ticks used R2 poses over 0.5 s old, first at {old[0][0]:.3f} s"
    assert sum(2.6 <= phase(now) < 3.5 for now, _, _ in collect.ticks) > 50  # it ticked through the replay
    counts = outcome.rejections
    assert counts.get("R2.counter_not_advancing", 0) >= 20, counts
    assert counts.get("R2.too_old", 0) >= 20, counts
    # while R2 is stale, its follower R1 is stopped too
    stopped = [o.stopped for n, _, o in collect.ticks if 2.2 <= phase(n) < 3.5]
    assert all("R2" in s and "R1" in s and LEADER_STOPPED in s["R1"] for s in stopped), stopped[:3]
    # fresh data resumes R2 (after resume_samples samples and the resume hold) and R1 with it;
    # on a busy machine a stall of the publisher can stop them again for a while, so the
    # bound is loose: moving on a fifth of the ticks of 4.2-5.8 s
    resumed = {e.robot for e in outcome.events if e.kind == "resume" and phase(e.time_s) >= 3.5}
    assert {"R1", "R2"} <= resumed, outcome.events
    late = [o for n, _, o in collect.ticks if 4.2 <= phase(n) < 5.8]
    moving = sum(o.applied["R2"] != (0.0, 0.0) and o.applied["R1"] != (0.0, 0.0) for o in late)
    assert moving > 0.2 * len(late), (moving, len(late), counts, outcome.events)
