"""Session-log layouts: size per hour and finalise time, streamed vs finalised vs small chunks.

    python benchmarks/bench_mcap_layout.py SESSION_FOLDER...

For each session (e.g. a 30 s ``labctl sim`` and a 30 s ``labctl run``) it reports, extrapolated
to one hour of control time:

* ``before``: labctl's own topics only, streamed — what the recorder wrote before the Foxglove
  view (the same records minus the Foxglove channels);
* ``streamed``: what the recorder streams now (crash-safe layout, while recording);
* ``finalised``: the chunked (zstd, 64 KiB), indexed log a clean close leaves, and the time
  to finalise it (the recorder's own figure in session.json, and measured again here);
* ``small chunks``: the alternative — write zstd chunks as the run goes, one per batch the
  telemetry hub hands over (4 ticks ≈ 20 ms at 200 Hz), so a crash loses at most a batch and a
  recovery pass would add the summary; its size, and its write cost per tick.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from labctl.session.finalise import rewrite_chunked
from labctl.session.format import TOPIC_TICK
from labctl.session.foxglove import SCHEMAS as FOXGLOVE_SCHEMAS
from labctl.session.mcap_scan import scan_messages
from labctl.session.writer import SCHEMAS

TICKS_PER_BATCH = 4


def _batched(messages: list[tuple[str, int, bytes]], out: Path, chunked: bool) -> float:
    """Write ``messages`` (zstd chunks or unchunked), flushed every TICKS_PER_BATCH ticks; seconds taken."""
    started = time.perf_counter()
    with open(out, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, use_chunking=chunked)
        writer.start(profile="labctl", library="bench")
        ids = {}
        for topic, schema in SCHEMAS.items():
            sid = writer.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            ids[topic] = writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        ticks = 0
        for topic, log_time, data in messages:
            writer.add_message(ids[topic], log_time=log_time, publish_time=log_time, data=data)
            if topic == TOPIC_TICK:
                ticks += 1
                if ticks % TICKS_PER_BATCH == 0:
                    if chunked:
                        writer.flush()
                    else:
                        f.flush()
        writer.finish()
    return time.perf_counter() - started


def report(folder: Path) -> None:
    meta = json.loads((folder / "session.json").read_text())
    final = folder / "log.mcap"
    messages = [(t, lt, bytes(d)) for t, lt, d in scan_messages(final.read_bytes())]
    ticks = sum(1 for t, _, _ in messages if t == TOPIC_TICK)
    hours = ticks * meta["tick_s"] / 3600.0
    foxglove_bytes = sum(9 + 24 + len(d) for t, _, d in messages if t in FOXGLOVE_SCHEMAS)
    foxglove_schema_bytes = sum(len(json.dumps(s)) for s in FOXGLOVE_SCHEMAS.values())
    streamed = meta["log_bytes_streamed"]
    before = streamed - foxglove_bytes - foxglove_schema_bytes
    with tempfile.TemporaryDirectory() as tmp:
        again = Path(tmp) / "again.mcap"
        started = time.perf_counter()
        rewrite_chunked(final, again, SCHEMAS)
        finalise_again = time.perf_counter() - started
        small = Path(tmp) / "small.mcap"
        small_s = _batched(messages, small, chunked=True)
        small_size = small.stat().st_size
        stream_s = _batched(messages, Path(tmp) / "streamed.mcap", chunked=False)
    mb_h = lambda n: f"{n / hours / 1e6:8.0f} MB/h"
    print(f"{folder.name}: {meta['kind']}, {ticks} ticks ({ticks * meta['tick_s']:.1f} s), {len(messages)} messages")
    print(f"  before (labctl topics, streamed) {mb_h(before)}")
    print(f"  streamed now (+ Foxglove view)   {mb_h(streamed)}")
    print(f"  finalised (zstd 64 KiB, indexed) {mb_h(final.stat().st_size)}   finalise {meta['finalise_s']:.3f} s "
          f"(again here {finalise_again:.3f} s) -> {meta['finalise_s'] / hours:.0f} s per hour of log")
    print(f"  small chunks (1 per {TICKS_PER_BATCH} ticks)    {mb_h(small_size)}   write {small_s / ticks * 1e6:.0f} us/tick"
          f" (streamed: {stream_s / ticks * 1e6:.0f} us/tick)")


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        report(Path(arg))
