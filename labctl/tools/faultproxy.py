"""A fault-injecting TCP proxy: added delay, loss, a cut that heals, connections reset.

    python -m labctl.tools.faultproxy --listen 10.213.0.1:7461 --connect 10.213.0.1:7460 --delay 0.02

Each accepted connection is forwarded to ``--connect``, both directions alike. Faults (changed
at run time by one command per line on stdin: ``delay S``, ``loss P [STALL_S]``, ``cut``,
``heal``, ``reset``, ``stats``; each answered by one JSON line of counters on stdout):

* delay [s]: every chunk is written ``delay`` after it was read (order kept);
* loss: the links labctl uses run over TCP, where a lost segment is retransmitted and what
  the application sees is its byte stream stalling for about a retransmission timeout
  (Linux's minimum is 0.2 s), everything behind it held too. So with probability ``P`` per
  chunk read, that chunk and all after it in its direction wait ``STALL_S`` more [s];
* cut: nothing is forwarded, the sockets stay open (a pulled cable, not a reset); buffers fill
  up to ``--buffer`` bytes per direction, then the proxy stops reading (TCP backpressure, as
  the real peer's full window); ``heal`` forwards what was held and resumes;
* reset: every open connection is closed now (the peers see a reset and reconnect).

Pure asyncio, bounded memory (``--buffer`` plus two 16 KiB chunks per direction and connection).
Counters are totals.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import sys
import time
from dataclasses import asdict, dataclass, field

import orjson

from labctl.runtime.clock import try_realtime_priority

CHUNK_BYTES = 16 * 1024
TCP_MIN_RTO_S = 0.2


@dataclass
class Faults:
    """The faults applied now (read per chunk)."""

    delay_s: float = 0.0
    loss: float = 0.0
    """Probability per chunk of a retransmission stall."""
    stall_s: float = TCP_MIN_RTO_S
    cut: bool = False


@dataclass
class Counters:
    connections: int = 0
    bytes_forwarded: int = 0
    chunks: int = 0
    stalls: int = 0
    resets: int = 0
    refused: int = 0
    """Connections accepted whose target could not be reached."""
    held_bytes: int = 0
    """Bytes read but not yet written (now)."""


@dataclass
class _Direction:
    queue: asyncio.Queue
    held: int = 0


@dataclass
class FaultProxy:
    """Listens on ``listen`` and forwards to ``target`` (each ``(host, port)``) with :attr:`faults`."""

    listen: tuple[str, int]
    target: tuple[str, int]
    faults: Faults = field(default_factory=Faults)
    buffer_bytes: int = 1024 * 1024
    seed: int = 0
    counters: Counters = field(default_factory=Counters)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)
        self._healed = asyncio.Event()
        self._healed.set()
        self._server: asyncio.base_events.Server | None = None
        self._links: set[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = set()
        self._tasks: set[asyncio.Task] = set()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self.listen)
        if self.listen[1] == 0:
            self.listen = self._server.sockets[0].getsockname()[:2]

    def set_cut(self, cut: bool) -> None:
        self.faults.cut = cut
        if cut:
            self._healed.clear()
        else:
            self._healed.set()

    def reset(self) -> None:
        """Close every open connection now."""
        for a, b in list(self._links):
            for w in (a, b):
                w.transport.abort()
        self.counters.resets += len(self._links)

    def stats(self) -> dict:
        return {**asdict(self.counters), **asdict(self.faults)}

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        self.reset()
        for t in list(self._tasks):
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._server is not None:
            await self._server.wait_closed()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            up_reader, up_writer = await asyncio.open_connection(*self.target)
        except OSError:
            self.counters.refused += 1
            writer.transport.abort()
            return
        self.counters.connections += 1
        link = (writer, up_writer)
        self._links.add(link)
        pumps = [self._spawn(self._pump(reader, up_writer)), self._spawn(self._pump(up_reader, writer))]
        try:
            await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._links.discard(link)
            for p in pumps:
                p.cancel()
            for w in link:
                w.transport.abort()

    def _spawn(self, coro) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """One direction: a reader stamping chunks into a bounded queue, a writer releasing them."""
        d = _Direction(asyncio.Queue(maxsize=max(1, self.buffer_bytes // CHUNK_BYTES)))
        sender = self._spawn(self._send(d, writer))
        try:
            stall_until = 0.0
            while chunk := await reader.read(CHUNK_BYTES):
                now = time.monotonic()
                if self.faults.loss > 0 and self._rng.random() < self.faults.loss:
                    stall_until = max(stall_until, now) + self.faults.stall_s
                    self.counters.stalls += 1
                release = max(now + self.faults.delay_s, stall_until)
                d.held += len(chunk)
                self.counters.held_bytes += len(chunk)
                await d.queue.put((release, chunk))  # full: stop reading (backpressure)
            await d.queue.put((0.0, b""))
            await sender
        finally:
            sender.cancel()
            self.counters.held_bytes -= d.held

    async def _send(self, d: _Direction, writer: asyncio.StreamWriter) -> None:
        while True:
            release, chunk = await d.queue.get()
            if not chunk:
                writer.write_eof()
                return
            wait = release - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            await self._healed.wait()
            writer.write(chunk)
            await writer.drain()
            d.held -= len(chunk)
            self.counters.held_bytes -= len(chunk)
            self.counters.bytes_forwarded += len(chunk)
            self.counters.chunks += 1


def _endpoint(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def apply_command(proxy: FaultProxy, line: str) -> dict:
    """One stdin command (see the module docstring); returns the counters, or an error."""
    words = line.split()
    try:
        match words:
            case ["delay", s]:
                proxy.faults.delay_s = max(0.0, float(s))
            case ["loss", p, *stall]:
                proxy.faults.loss = min(1.0, max(0.0, float(p)))
                if stall:
                    proxy.faults.stall_s = max(0.0, float(stall[0]))
            case ["cut"]:
                proxy.set_cut(True)
            case ["heal"]:
                proxy.set_cut(False)
            case ["reset"]:
                proxy.reset()
            case ["stats"] | []:
                pass
            case _:
                return {"error": f"unknown command {line.strip()!r}"}
    except ValueError as exc:
        return {"error": f"{line.strip()!r}: {exc}"}
    return proxy.stats()


async def _serve(args: argparse.Namespace) -> None:
    proxy = FaultProxy(args.listen, args.connect, Faults(args.delay, args.loss, args.stall), args.buffer, args.seed)
    await proxy.start()
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    print(orjson.dumps({"ready": f"{proxy.listen[0]}:{proxy.listen[1]}"}).decode(), flush=True)
    try:
        while line := await reader.readline():
            print(orjson.dumps(apply_command(proxy, line.decode())).decode(), flush=True)
    finally:
        await proxy.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m labctl.tools.faultproxy", description=__doc__.split("\n")[0])
    p.add_argument("--listen", type=_endpoint, required=True, help="HOST:PORT to accept on")
    p.add_argument("--connect", type=_endpoint, required=True, help="HOST:PORT to forward to")
    p.add_argument("--delay", type=float, default=0.0, help="added one-way delay [s]")
    p.add_argument("--loss", type=float, default=0.0, help="probability per chunk of a retransmission stall")
    p.add_argument("--stall", type=float, default=TCP_MIN_RTO_S, help="length of one stall [s]")
    p.add_argument("--buffer", type=int, default=1024 * 1024, help="bytes held per direction before reading stops")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--realtime", type=int, default=0, metavar="PRIORITY",
                   help="run under SCHED_FIFO at this priority (the network it stands in for is the kernel's, "
                        "which real-time ticks do not starve; 0: normal scheduling)")
    args = p.parse_args(argv)
    if args.realtime and not try_realtime_priority(args.realtime):
        p.error(f"--realtime {args.realtime}: SCHED_FIFO refused (needs root or CAP_SYS_NICE)")
    try:
        asyncio.run(_serve(args))
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
