"""The simulated floor as the daemon's hardware sees it: a plant that advances tick by tick.

``frame(k)`` first advances the plant until it has integrated k ticks (holding the last
command across ticks the caller skipped, as a real robot would), then returns a noisy
pose frame. ``apply(commands)`` sets what the robots do from now on. Driving it from the
tick index keeps a simulated run identical whatever clock drives it. On the array plant
(large formations) the held commands are an (n, 2) array, taken whole from an array tick's
applied commands.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from labctl.build import build_plant
from labctl.core.kinematics import Pose, Vector2
from labctl.profile import Profile
from labctl.runtime.ports import PoseFrame
from labctl.sim.plant_array import ArrayPlant


class SimWorld:
    """The profile's robots on the simulated floor."""

    def __init__(self, profile: Profile) -> None:
        self.plant = build_plant(profile)
        self.h = profile.tick_s
        self.ticks_done = 0
        self.pending: dict[str, Vector2] = {}
        self.last_measured: dict[str, Pose] = {}
        self.last_truth: dict[str, Pose] = {}
        self._rows = np.zeros((len(self.plant.names), 2)) if isinstance(self.plant, ArrayPlant) else None
        self._index = {name: i for i, name in enumerate(self.plant.names)}

    def frame(self, k: int, receive_time: float | None = None) -> PoseFrame:
        """Advance to tick k and measure; capture time is the simulated time k·h [s]."""
        plant, rows = self.plant, self._rows
        while self.ticks_done < k:
            if rows is None:
                plant.apply(self.pending)
            else:
                plant.apply_array(rows)  # type: ignore[union-attr]
            plant.advance()
            self.ticks_done += 1
        self.last_truth, self.last_measured = self.plant.observe()
        t = k * self.h
        return PoseFrame(k, t if receive_time is None else receive_time, self.last_measured, capture_time=t)

    def apply(self, commands: Mapping[str, Vector2]) -> None:
        """Commands (v [m/s], ω [rad/s]) from now on; a robot not named keeps its last command."""
        if self._rows is None:
            self.pending.update(commands)
            return
        whole = self.plant.command_rows(commands)  # type: ignore[union-attr]
        if whole is not None:
            self._rows = whole
            return
        index, rows = self._index, self._rows
        for name, command in commands.items():
            i = index.get(name)
            if i is not None:
                rows[i] = command

    def disturbances(self) -> dict[str, Vector2]:
        return self.plant.disturbances()
