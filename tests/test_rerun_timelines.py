"""Time lines of a run in Rerun: ``tick``, ``control_time`` (k·h) and ``wall_time`` on every
entity; safety events at their tick's control time (not the daemon clock's seconds) in the
live stream (what a real gRPC server received), the saved .rrd and a replayed session, checked
against the ticks of the session log; ``rerun rrd verify`` clean on all three."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import RealTimeClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.session.playback import play_to_rerun
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.telemetry.rerun import RerunTarget, RerunTelemetry
from labctl.telemetry.rerun.viewer import listening
from tests.conftest import free_port, load, stop_processes

RERUN_CLI = Path(sys.executable).with_name("rerun")
RERUN_BIN = Path(__import__("rerun_cli").__file__).with_name("rerun")
"""The binary itself: the ``rerun`` script is a wrapper whose child outlives a terminate."""
ESTOP_TICK, CLEAR_TICK = 150, 260


def _verify(path: Path, footers: bool = True) -> None:
    args = [str(RERUN_CLI), "rrd", "verify", str(path)] + ([] if footers else ["--check-footers", "false"])
    result = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "verified without error" in result.stdout + result.stderr


def _values(column) -> list:
    """A column as Python values; durations and timestamps as integer ns."""
    import pyarrow as pa

    if pa.types.is_duration(column.type) or pa.types.is_timestamp(column.type):
        return column.cast(pa.int64()).to_pylist()
    return column.to_pylist()


def _timelines(path: Path) -> dict[str, list[dict]]:
    """entity path → list of {tick, control_s, wall_s (or None), text (events)} of its rows."""
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the live capture has no footer
        for chunk in RrdReader(path).stream():
            if chunk.is_static:
                continue
            batch = chunk.to_record_batch()
            names = batch.schema.names
            if "tick" not in names:
                continue
            col = {n: _values(batch.column(names.index(n))) for n in names}
            rows = out.setdefault(chunk.entity_path, [])
            for i, k in enumerate(col["tick"]):
                ct = col["control_time"][i]
                wall = col.get("wall_time", [None] * len(col["tick"]))[i]
                text = col.get("TextLog:text", [None] * len(col["tick"]))[i]
                rows.append({"tick": k, "control_s": None if ct is None else ct / 1e9,
                             "wall_s": None if wall is None else wall / 1e9, "text": text and text[0]})
    return out


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """A 3 s simulated run in real time (e-stop at ESTOP_TICK, cleared at CLEAR_TICK) recorded as a session,
    streamed live to a real Rerun gRPC server that saves what it gets, saved by the sink, and
    the session replayed into Rerun: (profile, session, {live, saved, replayed: path})."""
    tmp = tmp_path_factory.mktemp("timelines")
    profile = load("paper-exp1-adrc", duration_s=3.0)
    port = free_port()
    live, saved, replayed = tmp / "live.rrd", tmp / "saved.rrd", tmp / "replayed.rrd"
    mp = pytest.MonkeyPatch()
    mp.setenv("RERUN_ANALYTICS", "0")
    mp.setenv("CI", "1")
    server = subprocess.Popen([str(RERUN_BIN), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                               "--save", str(live)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while not listening(port):
            assert server.poll() is None and time.monotonic() < deadline, "the Rerun server did not start"
            time.sleep(0.05)
        target = RerunTarget(mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy", path=saved)
        sink = RerunTelemetry(profile, target, queue_length=100_000, max_pending_bytes=256 << 20)
        recorder = SessionRecorder(tmp / "session", profile, "run")
        sink.start()
        clock = RealTimeClock()  # events carry the monotonic clock's seconds, far from k·h
        source, links, _ = build_drivers(profile, clock)
        daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[recorder, sink])
        pending = [(ESTOP_TICK, lambda d: d.estop("test e-stop")), (CLEAR_TICK, lambda d: d.clear_estop("test clear"))]

        def hook(k: int) -> None:  # at the first tick at or after each mark: a late tick is skipped, not run
            while pending and k >= pending[0][0]:
                pending.pop(0)[1](daemon)

        daemon._hooks.append(hook)
        try:
            outcome = asyncio.run(daemon.run())
        finally:
            clock.close()
        assert outcome.exit_code == EXIT_OK
        recorder.finalize(exit_code=outcome.exit_code)
        assert sink.wait_closed(30), "the writer did not finish"
        assert sink.drops == 0 and sink.trouble() is None, sink.trouble()
        session = read_session(tmp / "session")
        play_to_rerun(session, f"save:{replayed}", 0.0)
    finally:
        stop_processes([server])  # SIGTERM: the server has written what it received
        mp.undo()
    return profile, session, {"live": live, "saved": saved, "replayed": replayed}


@pytest.mark.parametrize("which", ["live", "saved", "replayed"])
def test_rrd_verify_is_clean(recordings, which):
    _verify(recordings[2][which], footers=which != "live")


@pytest.mark.parametrize("which", ["live", "saved", "replayed"])
def test_events_sit_at_their_ticks_control_time(recordings, which):
    profile, session, paths = recordings
    logged = sorted((e["tick"], e["kind"]) for e in session.events)
    assert any(k == "estop" and t >= ESTOP_TICK for t, k in logged), logged
    assert any(k == "clear" and t >= CLEAR_TICK for t, k in logged), logged
    assert all(abs(e["time_s"] - e["tick"] * profile.tick_s) > 1.0 for e in session.events), "k·h ≠ daemon clock"
    events = _timelines(paths[which])["/events"]
    got = sorted((row["tick"], row["text"].split()[0]) for row in events)
    assert got == logged
    for row in events:
        assert row["control_s"] == pytest.approx(row["tick"] * profile.tick_s, abs=1e-9), row


@pytest.mark.parametrize("which", ["live", "saved", "replayed"])
def test_every_series_has_tick_control_time_and_wall_time(recordings, which):
    profile, session, paths = recordings
    lines = _timelines(paths[which])
    for entity in ("/series", "/arena/robots", "/arena/trails", "/events"):
        rows = sorted(lines[entity], key=lambda r: r["tick"])
        assert rows, entity
        for row in rows:
            assert row["control_s"] == pytest.approx(row["tick"] * profile.tick_s, abs=1e-9), (entity, row)
            assert row["wall_s"] is not None, (entity, row)
        walls = [r["wall_s"] for r in rows]
        assert walls == sorted(walls), entity
        assert abs(walls[0] - time.time()) < 3600, "wall_time is Unix time"
    ticks = [r["tick"] for r in lines["/series"]]
    every = 1 if which != "live" else max(round(1 / (profile.tick_s * 50.0)), 1)  # the live rate: 50 Hz
    assert max(ticks) >= session.ticks[-1]["tick"] - every
    assert all(k % every == 0 for k in ticks)
