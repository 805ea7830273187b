"""Closed loop of the formation controller against the plant simulator, one tick at a time.

``SimulatedLab.step(k)`` is the whole tick at control time t = k·h: the world advances to
tick k and measures (noisy poses), the shared ControlTick (controllers + safety supervisor)
computes the applied commands, the world takes them, the tick is recorded. It never reads
a clock, so a run depends only on the profile and its seed.
"""

from __future__ import annotations

import gc
import math
from array import array
from collections.abc import Callable, Mapping
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np

from labctl.core.kinematics import Vector2
from labctl.gcpause import collector_paused
from labctl.profile import Profile
from labctl.runlog import RunLog, RunLogBuilder
from labctl.runtime.control_tick import ControlTick
from labctl.runtime.safety import SafetyEvent
from labctl.sim.log_rows import BlockRows
from labctl.sim.world import SimWorld
from labctl.telemetry import TelemetrySample

if TYPE_CHECKING:  # the recorder (and its MCAP writer) is imported by whoever records
    from labctl.session.recorder import SessionRecorder


class SimulatedLab:
    """The profile's formation on the simulated floor. Call ``step(k)`` for k = 0, 1, 2, …"""

    def __init__(self, profile: Profile, recorder: SessionRecorder | None = None, batch: int = 200,
                 path: str = "auto", bulk: bool = True) -> None:
        """``path``: the tick's implementation (``ControlTick``'s auto, scalar or array); ``bulk``:
        blocks of regular scalar ticks go to the recorder as rows gathered from the run log's
        (:mod:`labctl.sim.log_rows`; the same log), else tick by tick."""
        self.profile = profile
        self.recorder = recorder
        self.batch = batch
        self._pending: list[tuple] = []
        """Ticks not yet handed to the recorder: (k, out, frame, truth, disturbances), the truth
        only in bulk (else it went to the recorder at once)."""
        self._heads = array("d")
        """The pending ticks' head columns of a tick row (:data:`labctl.session.packing.HEAD` each)."""
        self._block_rows: BlockRows | None = None
        self._block_start = (0, 0)
        """(ticks the run log had spilled, ticks in its memory) when the pending block began."""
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
        self._bulk = (bulk and callable(getattr(recorder, "consume_rows", None)) and self.tick.path == "scalar"
                      and not self.world.array_plant)
        """Blocks go in bulk: a recorder that takes rows (a SessionRecorder), the scalar tick and plant."""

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
            if not isinstance(disturbances, dict):
                disturbances = world.disturbances()
            if self._bulk:  # the truth waits for the block (its rows come from the run log's, else tick by tick)
                self._pending.append((k, out, frame, world.last_truth, disturbances))
                ct = frame.capture_time
                self._heads.extend((k, out.time_s, out.time_s, 0.0, math.nan, 1.0, frame.frame_number, frame.receive_time,
                                    math.nan if ct is None else ct))
            else:
                self._pending.append((k, out, frame, None, None))
                self.recorder.write_truth(k, out.time_s, world.last_truth, disturbances)
            if len(self._pending) >= self.batch:
                self.flush()
        return out.applied

    def flush(self) -> None:
        """Hand pending ticks to the recorder: a block of regular ticks as rows in bulk, any
        other block tick by tick (the same records either way)."""
        if self.recorder is None or not self._pending:
            return
        pending, heads, self._pending, self._heads = self._pending, self._heads, [], array("d")
        start, self._block_start = self._block_start, (self.log.spilled, len(self.log.t))
        if self._bulk and self._hand_rows(pending, heads, start):
            return
        if self._bulk:
            for k, out, _, truth, disturbances in pending:
                self.recorder.write_truth(k, out.time_s, truth, disturbances)
        self.recorder.consume([TelemetrySample(k, out.time_s, out.time_s, 0.0, math.nan, frame, self.link_up, (), out)
                               for k, out, frame, _, _ in pending], 0)

    def _hand_rows(self, pending: list[tuple], heads: array, start: tuple[int, int]) -> bool:
        """Hand ``pending`` over as rows gathered from the run log's; False (nothing handed)
        when a tick is not regular or the run log spilled its rows during the block."""
        spilled, first = start
        if self.log.spilled != spilled or len(self.log.t) - first != len(pending):
            return False
        _, out, frame, truth, _ = pending[0]
        rows = self._block_rows
        if rows is None or not (rows.links(self.link_up) and rows.regular(frame, out, truth)):
            rows = self._block_rows = BlockRows.of(self.names, frame, out, self.link_up, truth)
        if rows is None or not all(rows.regular(f, o, t) for _, o, f, t, _ in pending):
            return False
        width = len(self.names) * self.log.WIDTH
        table = np.frombuffer(self.log.rows, dtype=float)[first * width:].reshape(len(pending), width)
        tick_rows, truth_rows = rows.rows(np.frombuffer(heads, dtype=float).reshape(len(pending), -1), table)
        self.recorder.consume_rows(rows.layout, tick_rows, rows.truth_keys, truth_rows,  # type: ignore[union-attr]
                                   pending[0][0], pending[-1][0], len(pending))
        return True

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
    stop: Callable[[], bool] | None = None,
) -> RunLog:
    """Run the whole profile as fast as the CPU allows; ``progress(done, total)`` every 200 ticks.

    With a recorder, the session log is written every 200 ticks as the run goes (its meta names
    the tick ``path`` used, which replay runs again). ``stop`` is asked after every tick: True
    ends the run there (the log, and the recorder, then hold every tick run so far).
    """
    lab = SimulatedLab(profile, recorder, path=path)
    n = done = profile.n_ticks()
    with collector_paused():  # young collections run every 200 ticks
        for k in range(n):
            lab.step(k)
            if k % 200 == 0:
                gc.collect(0)
                if progress is not None:
                    progress(k + 1, n)
            if stop is not None and stop():
                done = k + 1
                break
        if progress is not None:
            progress(done, n)
    lab.flush()
    return lab.result()
