"""Read-only mappings over one array tick's results: what ``TickOutput`` holds on the array path.

Each view is a snapshot (its arrays are not written after the tick) and makes its Python
objects (``Pose``, ``RobotResult``, command tuples) only when a consumer asks for a robot (once:
they are kept), so a tick of a thousand robots does not build a thousand objects nobody reads.
Consumers that handle every robot read the arrays instead: ``names`` (graph order), ``mask``
(which robots the view holds) and the view's arrays (``FreshPoses.x/y/theta``,
``Results.arrays``: :class:`~labctl.core.formation_array.FormationArrays`, ``Applied.v/w``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence

import numpy as np

from labctl.core.formation import RobotResult
from labctl.core.formation_array import FormationArrays
from labctl.core.kinematics import Pose, Vector2


class _MaskedView(Mapping):
    """Names where ``mask`` holds, in index order; subclasses make the value of index i."""

    def __init__(self, names: Sequence[str], index: Mapping[str, int], mask: np.ndarray) -> None:
        self._names, self._index, self._mask = names, index, mask
        self._made: dict[str, object] = {}

    @property
    def names(self) -> Sequence[str]:
        return self._names

    @property
    def mask(self) -> np.ndarray:
        return self._mask

    def _value(self, i: int):
        raise NotImplementedError

    def __getitem__(self, name: str):
        made = self._made.get(name)
        if made is not None:
            return made
        i = self._index.get(name)
        if i is None or not self._mask[i]:
            raise KeyError(name)
        made = self._made[name] = self._value(i)
        return made

    def get(self, name: str, default=None):  # type: ignore[override]
        try:
            return self[name]
        except KeyError:
            return default

    def __contains__(self, name: object) -> bool:
        i = self._index.get(name)  # type: ignore[call-overload]
        return i is not None and bool(self._mask[i])

    def _indices(self) -> np.ndarray:
        return np.flatnonzero(self._mask)

    def __iter__(self) -> Iterator[str]:
        names = self._names
        return (names[i] for i in self._indices())

    def __len__(self) -> int:
        return int(np.count_nonzero(self._mask))

    def items(self):  # type: ignore[override]
        names = self._names
        return [(names[i], self[names[i]]) for i in self._indices()]

    def values(self):  # type: ignore[override]
        names = self._names
        return [self[names[i]] for i in self._indices()]


class FreshPoses(_MaskedView):
    """Robot → its fresh pose (x [m], y [m], θ [rad]) this tick, in the order the bodies were
    first seen (``order``: body indices), as the scalar gate's dict."""

    def __init__(self, names, index, mask, x: np.ndarray, y: np.ndarray, theta: np.ndarray, order: np.ndarray) -> None:
        super().__init__(names, index, mask)
        self.x, self.y, self.theta = x, y, theta
        self._order = order

    def _indices(self) -> np.ndarray:
        order = self._order
        return order[self._mask[order]]

    def _value(self, i: int) -> Pose:
        return Pose(float(self.x[i]), float(self.y[i]), float(self.theta[i]))


class Results(_MaskedView):
    """Robot → its ``RobotResult`` this tick (the robots the controller computed)."""

    def __init__(self, names, index, out: FormationArrays) -> None:
        super().__init__(names, index, out.computed)
        self.arrays = out

    def _value(self, i: int) -> RobotResult:
        return self.arrays.result(i)


class Applied(_MaskedView):
    """Robot → the applied command (v [m/s], ω [rad/s]) for every robot the supervisor commands."""

    def __init__(self, names, index, controlled: np.ndarray, v: np.ndarray, w: np.ndarray) -> None:
        super().__init__(names, index, controlled)
        self.v, self.w = v, w

    def _value(self, i: int) -> Vector2:
        return (float(self.v[i]), float(self.w[i]))


class ControllerState(_MaskedView):
    """Robot → its controller state in the scalar path's form (robots with a state)."""

    def __init__(self, names, index, controller) -> None:
        super().__init__(names, index, np.zeros(len(names), dtype=bool))
        self._controller = controller

    def __contains__(self, name: object) -> bool:
        i = self._index.get(name)  # type: ignore[call-overload]
        return i is not None and self._controller.has_state(i)

    def __iter__(self) -> Iterator[str]:
        return (n for i, n in enumerate(self._names) if self._controller.has_state(i))

    def __len__(self) -> int:
        return sum(1 for _ in self)

    def __getitem__(self, name: str):
        if name not in self:
            raise KeyError(name)
        return self._controller.state_of(self._index[name])

    def items(self):  # type: ignore[override]
        return [(n, self[n]) for n in self]

    def values(self):  # type: ignore[override]
        return [self[n] for n in self]
