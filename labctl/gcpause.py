"""Pausing Python's cyclic garbage collector around loops that build many acyclic objects.

A simulation, a replay or a session read allocates tens of thousands of tuples and dicts;
each allocation burst would trigger collections that scan every live container (the cost
grows with the heap). None of that data has reference cycles, so reference counting frees
it; the collector is simply paused and restored.
"""

from __future__ import annotations

import gc
from contextlib import contextmanager
from typing import Iterator


@contextmanager
def collector_paused() -> Iterator[None]:
    """Disable the cyclic collector inside the block; restore its previous state after."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
