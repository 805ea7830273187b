"""Attack tests of the recorder's writer process on its result channel (its stdout, which the
recorder reads at close for the writer's counts): a hostile stand-in child, real processes and
pipes. Whatever comes back — a flood, a huge or garbled message, counts that lie — the recorder
never waits on the tick, holds a bounded amount of it, counts and reports the fault
(``recorder.writer_garbage``) and keeps every tick the writer recorded."""

from __future__ import annotations

import sys
import textwrap
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from labctl.session import writer as session_writer
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder

REAL_WRITER_THEN = """\
import os, sys
out = os.dup(1)  # the result channel; the real writer's own counts go nowhere
os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
sys.stdout = open(os.devnull, "w")
from labctl.session import writer
writer.main(sys.argv[-1:])
"""
"""A stand-in that writes the log as the real writer does, then sends ``out`` its own reply."""


def _stand_in(tmp_path: Path, monkeypatch, body: str) -> None:
    """Make the recorder start ``body`` (Python) as its writer process."""
    script = tmp_path / "hostile_writer.py"
    script.write_text(f"#!{sys.executable}\n" + textwrap.dedent(body))
    script.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(script))


def _record(tmp_path: Path, profile, samples, **kw) -> tuple[SessionRecorder, list[float]]:
    """Feed every sample in batches of 4 (as the hub does); the wall time of each consume [s]."""
    recorder = SessionRecorder(tmp_path / "s", profile, "run", **kw)
    walls = []
    for i in range(0, len(samples), 4):
        t0 = time.perf_counter()
        recorder.consume(samples[i:i + 4], 0)
        walls.append(time.perf_counter() - t0)
    return recorder, walls


def _finalize_bounded(recorder: SessionRecorder) -> tuple[float, int]:
    """finalize(); its wall time [s] and the peak of Python memory it allocated [bytes]."""
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        recorder.finalize(exit_code=0, reason="test")
        wall = time.monotonic() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return wall, peak


# Behaviour bounds, wide for a busy machine: the default close waits up to 60 s for a writer
# that is finishing a big file; a hostile one must be given up on well before that, and what
# it sends must never be held beyond the result channel's limit.
CLOSE_BOUND_S = 40.0
MEMORY_BOUND = 16 * session_writer.RESULT_LIMIT + (8 << 20)


def test_a_writer_that_never_reads_and_floods_its_result_channel(tmp_path, monkeypatch, one_second_sim):
    profile, samples = one_second_sim
    monkeypatch.setattr(session_writer, "GARBAGE_GRACE_S", 1.0)  # default 10 s
    _stand_in(tmp_path, monkeypatch, """\
        import os
        junk = bytes(range(256)) * 256
        while True:
            os.write(1, junk)
        """)
    recorder, walls = _record(tmp_path, profile, samples * 8, queue_length=40)
    assert float(np.median(walls)) < 0.005 and max(walls) < 5.0, (np.median(walls), max(walls))
    assert recorder.writer_drops > 0  # it took nothing: dropped and counted, never waited for
    t0 = time.monotonic()
    recorder.close(stall_s=1.0)  # given up on after 1 s without progress (default 10 s)
    _, peak = _finalize_bounded(recorder)
    assert time.monotonic() - t0 < CLOSE_BOUND_S, time.monotonic() - t0
    assert peak < MEMORY_BOUND, peak
    assert recorder._proc.poll() is not None  # given up on and reaped, not left flooding
    meta = read_session_meta(tmp_path / "s")
    assert meta["faults"]["recorder.writer_garbage"] == 1
    assert meta["recorder_error"]  # it wrote no log: said, not claimed as recorded


def test_a_writer_that_floods_its_result_channel_while_writing_keeps_every_tick(tmp_path, monkeypatch, one_second_sim):
    profile, samples = one_second_sim
    _stand_in(tmp_path, monkeypatch, """\
        import os, sys, threading
        from labctl.session import writer
        def flood():
            junk = b"not counts\\n" * 5000
            while True:
                os.write(1, junk)
        threading.Thread(target=flood, daemon=True).start()
        sys.exit(writer.main(sys.argv[-1:]))
        """)
    recorder, walls = _record(tmp_path, profile, samples)
    assert float(np.median(walls)) < 0.005, float(np.median(walls))
    wall, peak = _finalize_bounded(recorder)
    assert wall < CLOSE_BOUND_S and peak < MEMORY_BOUND, (wall, peak)
    session = read_session(tmp_path / "s")
    assert len(session.ticks) == len(samples) == session.meta["ticks"]
    assert session.meta["faults"]["recorder.writer_garbage"] == 1


@pytest.mark.parametrize("reply", [
    b"\xff\xfe" * (4 << 20),  # 8 MiB of bytes that are no text, no line end
    b"x" * (3 << 20) + b'\n{"ticks": 5, "frames": 5, "first_tick": 0, "last_tick": 4, "lost": 0, "write_error": ""}\n',
    b'{"ticks": 1000000000000, "frames": -3, "first_tick": "a", "last_tick": null, "lost": 0, "write_error": ""}\n',
    b'{"ticks": 7}\n',
    b"[1, 2, 3]\n",
    b"null\n",
    b'{"ticks": 1e400, "frames": 0, "first_tick": 0, "last_tick": 0, "lost": 0, "write_error": ""}\n',
], ids=["binary-8MiB", "3MiB-then-counts", "lying-counts", "missing-keys", "a-list", "null", "overflow"])
def test_a_garbled_reply_is_counted_and_every_written_tick_kept(tmp_path, monkeypatch, one_second_sim, reply):
    profile, samples = one_second_sim
    payload = tmp_path / "reply.bin"
    payload.write_bytes(reply)
    _stand_in(tmp_path, monkeypatch, REAL_WRITER_THEN + f"""\
with open({str(payload)!r}, "rb") as f:
    data = memoryview(f.read())
while data:
    data = data[os.write(out, data):]
""")
    recorder, _ = _record(tmp_path, profile, samples)
    wall, peak = _finalize_bounded(recorder)
    assert wall < CLOSE_BOUND_S and peak < MEMORY_BOUND, (wall, peak)
    session = read_session(tmp_path / "s")
    assert len(session.ticks) == len(samples) == session.meta["ticks"]
    assert session.meta["last_tick"] == samples[-1].tick and session.meta["first_tick"] == samples[0].tick
    assert session.meta["faults"]["recorder.writer_garbage"] == 1
    assert "recorder_error" not in session.meta  # the log is whole: nothing was lost


def test_the_real_writers_reply_is_taken_as_it_is(tmp_path, one_second_sim):
    profile, samples = one_second_sim
    recorder, _ = _record(tmp_path, profile, samples)
    recorder.finalize(exit_code=0, reason="test")
    session = read_session(tmp_path / "s")
    assert len(session.ticks) == len(samples) == session.meta["ticks"]
    assert "recorder.writer_garbage" not in session.meta["faults"]


def read_session_meta(folder: Path) -> dict:
    import json

    return json.loads((folder / "session.json").read_text())


def test_a_lossless_recorder_gives_up_on_a_writer_that_takes_nothing(tmp_path, monkeypatch, one_second_sim):
    """Simulation and replay wait for their writer, but not for ever: a writer that reads nothing
    ends the recording with an error after LOSSLESS_STALL_S without progress (a SIGSTOPped writer
    held a 300 s labctl sim idle for over 80 s)."""
    from labctl.session import recorder as session_recorder

    profile, samples = one_second_sim
    monkeypatch.setattr(session_recorder, "LOSSLESS_STALL_S", 0.5)
    monkeypatch.setattr(session_writer, "GARBAGE_GRACE_S", 1.0)
    _stand_in(tmp_path, monkeypatch, """\
        import time
        time.sleep(60)
        """)
    t0 = time.monotonic()
    recorder, _ = _record(tmp_path, profile, samples * 40, queue_length=40, lossless=True, in_process=False)
    assert time.monotonic() - t0 < CLOSE_BOUND_S
    assert "took nothing for 0.5 s" in recorder.write_error and recorder.lost > 0
    recorder.close(timeout_s=2.0, stall_s=0.5)
    _finalize_bounded(recorder)
    assert recorder._proc.poll() is not None  # reaped
    assert read_session_meta(tmp_path / "s")["recorder_error"]
