"""Telemetry off the tick: the tick pushes one sample per tick into bounded queues; consumers
(session recorder, Rerun) drain them in an asyncio task, in short slices between ticks.

The push is O(1) and never blocks: each consumer has its own ``collections.deque`` with a
``maxlen``; when a slow consumer lets its queue fill, the oldest samples drop and are counted.
"""

from __future__ import annotations

import collections
import time
from typing import TYPE_CHECKING, Mapping, NamedTuple, Protocol

from labctl.runtime.control_tick import TickOutput
from labctl.runtime.ports import PoseFrame

if TYPE_CHECKING:  # the drain task imports asyncio when it runs: `labctl sim` never does
    import asyncio


class TelemetrySample(NamedTuple):
    """One tick as telemetry sees it.

    tick k; time_s = k·h [s]; now [s, daemon clock] used for staleness; lateness_s and
    compute_s of the tick [s] (compute of the previous tick is known only afterwards, so
    ``compute_s`` is the previous tick's, NaN at k = 0); frame: the raw frame the tick read
    (None if no new frame); link_up per robot; requests: e-stop/clear requests applied at
    this tick as (kind, reason); out: the ControlTick result; extra_stops: stops decided
    outside the supervisor (robot → reason), e.g. a leader agent lost; faults: running
    fault totals by flat key (``link.R1.dropped_backpressure``, ``pose_source.stale``,
    ``safety.<cause>``), set about twice a second (None on the other ticks).
    """

    tick: int
    time_s: float
    now: float
    lateness_s: float
    compute_s: float
    frame: PoseFrame | None
    link_up: Mapping[str, bool]
    requests: tuple[tuple[str, str], ...]
    out: TickOutput
    extra_stops: Mapping[str, str] | None = None
    faults: Mapping[str, int] | None = None


class TelemetryConsumer(Protocol):
    """Something that takes batches of samples off the tick (recorder, Rerun)."""

    name: str
    queue_length: int

    def consume(self, samples: list[TelemetrySample], dropped: int) -> None:
        """Handle a batch (oldest first); ``dropped`` samples were lost before it."""
        ...

    def close(self) -> None: ...


class TelemetryHub:
    """Fans samples out to consumers through bounded queues; ``drain`` runs between ticks."""

    def __init__(self, consumers: list[TelemetryConsumer], slice_budget_s: float = 0.0015, batch: int = 50) -> None:
        self.consumers = consumers
        self.queues = {c.name: collections.deque(maxlen=c.queue_length) for c in consumers}
        self.pushed = 0
        self.taken = {c.name: 0 for c in consumers}
        self.dropped = {c.name: 0 for c in consumers}
        self.slice_budget_s = slice_budget_s
        self.batch = batch

    def push(self, sample: TelemetrySample) -> None:
        """O(1), never blocks; a full queue drops its oldest sample."""
        self.pushed += 1
        for q in self.queues.values():
            q.append(sample)

    def drain_once(self, budget_s: float | None = None) -> int:
        """Hand queued samples to consumers in batches until the time budget [s] is spent."""
        budget = self.slice_budget_s if budget_s is None else budget_s
        start = time.perf_counter()
        handled = 0
        for consumer in self.consumers:
            q = self.queues[consumer.name]
            while q and (budget <= 0 or time.perf_counter() - start < budget):
                n = min(len(q), self.batch)
                behind = self.pushed - self.taken[consumer.name] - len(q)
                dropped = behind - self.dropped[consumer.name]
                self.dropped[consumer.name] = behind
                items = [q.popleft() for _ in range(n)]
                self.taken[consumer.name] += n
                consumer.consume(items, max(dropped, 0))
                handled += n
        return handled

    async def run(self, stop: asyncio.Event, period_s: float = 0.02) -> None:
        """Drain in short slices every ``period_s`` [s] until ``stop``; then drain everything."""
        import asyncio

        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), period_s)
            except asyncio.TimeoutError:
                pass
            while self.drain_once() and not stop.is_set():
                await asyncio.sleep(0)

    def flush(self) -> None:
        """Drain everything (no budget) — at the end of a run."""
        self.drain_once(0.0)

    def close(self) -> None:
        self.flush()
        for consumer in self.consumers:
            consumer.close()

    def drop_counts(self) -> dict[str, int]:
        return dict(self.dropped)

