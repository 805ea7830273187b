"""A block of simulated ticks as session-log rows, in bulk from the run log's rows.

The run log (:class:`labctl.runlog.RunLogBuilder`) already copies every number of a tick into
one row of doubles per robot; the session log's tick and truth rows (:mod:`labctl.session.packing`)
hold the same numbers in another order. For a block of regular ticks (each with a whole frame,
every robot computed and commanded, no event, the key order of its first tick) this module
reorders the run log's rows into the session log's with one numpy gather per block, instead of
packing each tick in Python: the same doubles, bit for bit, so the log written is the same.
Any other block is packed tick by tick as before (:meth:`BlockRows.regular` says which).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from labctl.runlog import STATUS_CODES, RunLogBuilder
from labctl.session import packing

_PM, _PT, _CMD = 0, 3, 6
"""Offsets in a run-log robot row: measured pose (3), true pose (3), then PAIRS (2 each)."""
_PAIR = {key: 6 + 2 * i for i, key in enumerate(RunLogBuilder.PAIRS)}
_STATUS, _SAT = 6 + 2 * len(RunLogBuilder.PAIRS), 7 + 2 * len(RunLogBuilder.PAIRS)
SAME_CODES = {s: float(c) for s, c in STATUS_CODES.items()} == packing.STATUS_CODE
"""The run log and the session log code statuses alike (else no block goes in bulk)."""


class BlockRows:
    """Gathers of one layout: run-log rows of robots ``names`` → session tick rows and truth rows."""

    def __init__(self, names: Sequence[str], layout: packing.Layout, truth_keys: tuple[str, ...],
                 link_values: tuple[float, ...]) -> None:
        self.layout = layout
        self.truth_keys = truth_keys
        self.link_values = link_values
        width = RunLogBuilder.WIDTH
        at = {name: i * width for i, name in enumerate(names)}
        head = packing.HEAD + len(link_values)  # head columns and link_up come first in the source
        cols = list(range(packing.HEAD))
        for b in layout.frame:
            cols += [head + at[b] + _PM + j for j in range(3)]
        cols += [packing.HEAD + j for j in range(len(link_values))]
        for n in layout.results:
            r = head + at[n]
            cols += [r + _PAIR["u_raw"], r + _PAIR["u_raw"] + 1, r + _PAIR["error"], r + _PAIR["error"] + 1,
                     r + _PAIR["z_hat"], r + _PAIR["z_hat"] + 1, r + _PAIR["measurement"], r + _PAIR["measurement"] + 1,
                     r + _PAIR["reference"], r + _PAIR["reference"] + 1, r + _STATUS, r + _SAT]
        for n in layout.applied:
            cols += [head + at[n] + _CMD, head + at[n] + _CMD + 1]
        self._tick_cols = np.array(cols, dtype=np.intp)
        truth = []
        for n in truth_keys:
            r = at[n]
            truth += [r + _PT, r + _PT + 1, r + _PT + 2, r + _PAIR["disturbance"], r + _PAIR["disturbance"] + 1]
        self._truth_cols = np.array(truth, dtype=np.intp)
        self._robots = len(names)

    @classmethod
    def of(cls, names: Sequence[str], frame: Any, out: Any, link_up: Mapping[str, bool],
           truth: Mapping[str, Any]) -> BlockRows | None:
        """The gathers for ticks shaped like this one (a scalar tick's mappings), or None when
        its rows cannot come from the run log's (a robot missing, a key outside ``names``)."""
        if not SAME_CODES or not isinstance(frame.poses, dict) or not isinstance(out.results, dict):
            return None
        everyone = set(names)
        layout = packing.Layout(tuple(frame.poses), tuple(link_up), tuple(out.results), tuple(out.applied))
        if (set(layout.results) != everyone or not everyone.issuperset(layout.frame)
                or not everyone.issuperset(layout.applied) or set(truth) != everyone):
            return None
        return cls(names, layout, tuple(truth), tuple(1.0 if up else 0.0 for up in link_up.values()))

    def regular(self, frame: Any, out: Any, truth: Mapping[str, Any]) -> bool:
        """Whether a tick's rows are this layout's and hold only what a row holds (the conditions
        of :func:`labctl.session.packing.pack_tick`; its statuses are the run log's, which knows
        only the codes both logs share, and its link_up is checked once per block by :meth:`links`)."""
        if out.events or frame.stamps or frame.capture_on_daemon_clock:
            return False
        layout = self.layout
        return (tuple(frame.poses) == layout.frame and tuple(out.results) == layout.results
                and tuple(out.applied) == layout.applied and tuple(truth) == self.truth_keys)

    def links(self, link_up: Mapping[str, bool]) -> bool:
        """Whether ``link_up`` (a block's, read when the block is handed over) is this layout's."""
        return tuple(link_up) == self.layout.link and tuple(1.0 if up else 0.0 for up in link_up.values()) == self.link_values

    def rows(self, heads: np.ndarray, table: np.ndarray) -> tuple[bytes, bytes]:
        """(tick rows, truth rows) as bytes of doubles. ``heads``: (n, HEAD) tick, t, now,
        lateness, compute, has_frame, frame number, receive time, capture time per tick;
        ``table``: (n, robots · WIDTH) run-log rows of the same ticks."""
        n = len(heads)
        source = np.empty((n, packing.HEAD + len(self.link_values) + table.shape[1]))
        source[:, :packing.HEAD] = heads
        source[:, packing.HEAD:packing.HEAD + len(self.link_values)] = self.link_values
        source[:, packing.HEAD + len(self.link_values):] = table
        truth = np.empty((n, 2 + len(self._truth_cols)))
        truth[:, 0:2] = heads[:, 0:2]
        truth[:, 2:] = table[:, self._truth_cols]
        return source[:, self._tick_cols].tobytes(), truth.tobytes()
