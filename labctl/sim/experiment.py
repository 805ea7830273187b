"""Closed loop of the formation controller against the plant simulator, one tick at a time.

``SimulatedLab.step(k)`` is the whole tick at control time t = k·h: the world advances to
tick k and measures (noisy poses), the shared ControlTick (controllers + safety supervisor)
computes the applied commands, the world takes them, the tick is recorded. It never reads
a clock, so a run depends only on the profile and its seed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Mapping

import gc
import math
from dataclasses import asdict

from labctl.core.kinematics import Vector2
from labctl.gcpause import collector_paused
from labctl.profile import Profile
from labctl.runlog import RunLog, RunLogBuilder
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.safety import SafetyEvent
from labctl.sim.world import SimWorld
from labctl.telemetry import TelemetrySample

if TYPE_CHECKING:  # the recorder (and its MCAP writer) is imported by whoever records
    from labctl.session.recorder import SessionRecorder


class SimulatedLab:
    """The profile's formation on the simulated floor. Call ``step(k)`` for k = 0, 1, 2, …"""

    def __init__(self, profile: Profile, recorder: SessionRecorder | None = None, batch: int = 200,
                 path: str = "auto") -> None:
        """``path``: the tick's implementation (``ControlTick``'s auto, scalar or array)."""
        self.profile = profile
        self.recorder = recorder
        self.batch = batch
        self._pending: list[TelemetrySample] = []
        self.tick = ControlTick(profile, path=path)
        self.world = SimWorld(profile, pose_arrays=self.tick.path == "array")
        self.h = profile.tick_s
        self.names = list(self.tick.graph.order)
        self.link_up = {name: True for name in self.names}
        self.log = RunLogBuilder(self.names, dict(self.tick.graph.leader_of), profile.controller, profile.tick_s)
        self.events: list[SafetyEvent] = []
        meta = getattr(recorder, "meta", None)
        if isinstance(meta, dict):  # replay runs the tick path the session was recorded on (bit for bit)
            meta["tick_path"] = self.tick.path
        self._rows_in_order = self.world.array_plant and list(self.world.plant.names) == self.names
        """An array plant whose arrays are in the run log's order (they go in whole)."""

    def step(self, k: int) -> Mapping[str, Vector2]:
        """Run tick k; returns the applied commands (v [m/s], ω [rad/s]) per robot."""
        frame = self.world.frame(k)
        out = self.tick.run(k, frame, self.link_up)
        world = self.world
        world.apply(out.applied)
        truth = world.truth_rows if self._rows_in_order else None
        if truth is None:
            truth, disturbances = world.last_truth, world.disturbances()
        else:
            disturbances = world.disturbance_rows()
        self.log.record(out, frame.poses, truth, disturbances)
        self.events.extend(out.events)
        if self.recorder is not None:
            self._pending.append(TelemetrySample(k, out.time_s, out.time_s, 0.0, math.nan, frame, self.link_up, (), out))
            if not isinstance(disturbances, dict):
                disturbances = world.disturbances()
            self.recorder.write_truth(k, out.time_s, world.last_truth, disturbances)
            if len(self._pending) >= self.batch:
                self.flush()
        return out.applied

    def flush(self) -> None:
        """Hand pending ticks to the recorder."""
        if self.recorder is not None and self._pending:
            self.recorder.consume(self._pending, 0)
            self._pending = []

    def result(self) -> RunLog:
        return self.log.build(
            {
                "profile": self.profile.name,
                "seed": self.profile.seed,
                "front_point_l": self.profile.geometry.front_point_l,
                "events": [asdict(e) for e in self.events],
            }
        )


def simulate(
    profile: Profile,
    progress: Callable[[int, int], None] | None = None,
    recorder: SessionRecorder | None = None,
    path: str = "auto",
) -> RunLog:
    """Run the whole profile as fast as the CPU allows; ``progress(done, total)`` every 200 ticks.

    With a recorder, the session log is written every 200 ticks as the run goes (its meta names
    the tick ``path`` used, which replay runs again).
    """
    lab = SimulatedLab(profile, recorder, path=path)
    n = profile.n_ticks()
    with collector_paused():  # young collections run every 200 ticks
        for k in range(n):
            lab.step(k)
            if k % 200 == 0:
                gc.collect(0)
                if progress is not None:
                    progress(k + 1, n)
        if progress is not None:
            progress(n, n)
    lab.flush()
    return lab.result()
