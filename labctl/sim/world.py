"""The simulated floor as the daemon's hardware sees it: a plant that advances tick by tick.

``frame(k)`` first advances the plant until it has integrated k ticks (holding the last
command across ticks the caller skipped, as a real robot would), then returns a noisy
pose frame. ``apply(commands)`` sets what the robots do from now on. Driving it from the
tick index keeps a simulated run identical whatever clock drives it. On the array plant
(large formations) the held commands are an (n, 2) array, taken whole from an array tick's
applied commands; with ``pose_arrays`` its frames carry a :class:`PoseArray` (what the array
tick reads without per-robot objects) and the truth stays an (n, 3) array until asked for.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from labctl.build import build_plant
from labctl.core.kinematics import Pose, Vector2
from labctl.profile import Profile
from labctl.runtime.ports import PoseFrame
from labctl.runtime.pose_gate_array import PoseArray
from labctl.sim.plant_array import ArrayPlant


class SimWorld:
    """The profile's robots on the simulated floor."""

    def __init__(self, profile: Profile, pose_arrays: bool = False) -> None:
        self.plant = build_plant(profile)
        self.h = profile.tick_s
        self.ticks_done = 0
        self.pending: dict[str, Vector2] = {}
        self._measured: Mapping[str, Pose] = {}
        self._truth: Mapping[str, Pose] | np.ndarray = {}
        self.array_plant = array_plant = isinstance(self.plant, ArrayPlant)
        self._rows = np.zeros((len(self.plant.names), 2)) if array_plant else None
        self.pose_arrays = pose_arrays and array_plant
        self._index = {name: i for i, name in enumerate(self.plant.names)}
        self._same_names: object = None
        """The names sequence of the last array-view commands found to be the plant's own order."""

    @property
    def last_truth(self) -> Mapping[str, Pose]:
        """True poses [m, m, rad] of the last frame per robot (built from the array on first use)."""
        if isinstance(self._truth, np.ndarray):
            self._truth = self.plant._poses(self._truth)  # type: ignore[union-attr]
        return self._truth

    @property
    def last_measured(self) -> Mapping[str, Pose]:
        """Noisy poses of the last frame per robot."""
        return self._measured

    @property
    def truth_rows(self) -> np.ndarray | None:
        """(n, 3) true poses of the last frame in the plant's order, while not yet made a dict."""
        return self._truth if isinstance(self._truth, np.ndarray) else None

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
        if self.pose_arrays:
            self._truth, measured = plant.observe_arrays()  # type: ignore[union-attr]
            self._measured = PoseArray(plant.names, measured)
        else:
            self._truth, self._measured = plant.observe()
        t = k * self.h
        return PoseFrame(k, t if receive_time is None else receive_time, self._measured, capture_time=t)

    def apply(self, commands: Mapping[str, Vector2]) -> None:
        """Commands (v [m/s], ω [rad/s]) from now on; a robot not named keeps its last command."""
        if self._rows is None:
            self.pending.update(commands)
            return
        if self._array_view(commands):
            mask, v, w, rows = commands.mask, commands.v, commands.w, self._rows  # type: ignore[attr-defined]
            if np.count_nonzero(mask) == len(rows):
                rows[:, 0], rows[:, 1] = v, w
            else:
                rows[mask, 0], rows[mask, 1] = v[mask], w[mask]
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

    def _array_view(self, commands: Mapping[str, Vector2]) -> bool:
        """Whether ``commands`` is an array tick's view (names, mask, v, w) in the plant's order."""
        names = getattr(commands, "names", None)
        if names is None or not isinstance(getattr(commands, "mask", None), np.ndarray):
            return False
        if names is not self._same_names:
            if list(names) != list(self.plant.names):
                return False
            self._same_names = names
        return True

    def disturbances(self) -> dict[str, Vector2]:
        return self.plant.disturbances()

    def disturbance_rows(self) -> np.ndarray | None:
        """(n, 2) φ [m/s; world frame] in the plant's order on the array plant, else None."""
        return self.plant.disturbance_array() if self._rows is not None else None  # type: ignore[union-attr]
