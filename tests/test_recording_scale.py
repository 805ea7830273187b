"""Recording off the tick and runs of any length (issue 14.3, 14.6): the recorder's writer
process, rows of doubles that rebuild the same records, streaming metrics, a spilled run log."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from array import array

import numpy as np
import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from labctl.metrics import RunMetrics, clip_windows, compute_metrics, run_end_s, window_key
from labctl.runlog import RunLog, RunLogBuilder
from labctl.session import packing
from labctl.session.packing import sample_records
from labctl.session.reader import read_session
from labctl.session.recorder import SessionRecorder
from labctl.session.writer import records_of
from labctl.sim.experiment import SimulatedLab
from tests.conftest import load, stop_processes


class _Collect:
    """Stands in for the recorder: keeps what the simulation hands over."""

    def __init__(self) -> None:
        self.samples: list = []
        self.truths: list = []

    def consume(self, samples, dropped) -> None:
        self.samples += samples

    def write_truth(self, *args) -> None:
        self.truths.append(args)


@pytest.fixture(scope="module")
def samples():
    profile = load("paper-exp1-adrc", duration_s=2.0)
    sink = _Collect()
    lab = SimulatedLab(profile, sink)  # type: ignore[arg-type]
    for k in range(profile.n_ticks()):
        lab.step(k)
    lab.flush()
    return profile, sink.samples, lab


# -- rows of doubles rebuild the records byte for byte ---------------------------------------------

def test_tick_rows_rebuild_the_records_json_byte_for_byte(samples):
    _, got, _ = samples
    rows, layout, segments = array("d"), None, []
    for s in got:
        if layout is None or not packing.pack_tick(rows, s, layout):
            if rows:
                segments.append(("t", tuple(layout), rows.tobytes()))
                rows = array("d")
            layout = packing.layout_of(s, layout)
            assert packing.pack_tick(rows, s, layout)
    segments.append(("t", tuple(layout), rows.tobytes()))
    expected: list = []
    for s in got:
        sample_records(expected, s)
    rebuilt = records_of(segments)
    assert [orjson.dumps(r) for r in rebuilt] == [orjson.dumps(r) for r in expected]


def test_a_tick_with_events_or_requests_goes_as_plain_records(samples):
    _, got, _ = samples
    s = got[3]
    layout = packing.layout_of(s, None)
    for odd in (s._replace(requests=(("estop", "test"),)), s._replace(extra_stops={"R1": "leader lost"})):
        with pytest.raises(packing.Irregular):
            packing.pack_tick(array("d"), odd, layout)
    other = s._replace(link_up=dict(reversed(list(s.link_up.items()))))
    assert not packing.pack_tick(array("d"), other, layout)  # keys in another order: a new layout


# -- the recorder never blocks the tick ------------------------------------------------------------

def test_a_stalled_writer_costs_the_tick_nothing_and_its_drops_are_counted(tmp_path, samples):
    profile, got, _ = samples
    recorder = SessionRecorder(tmp_path / "s", profile, "run", queue_length=40)
    assert not recorder.lossless
    h = profile.tick_s
    got = [s._replace(tick=k, time_s=k * h) for k, s in enumerate(got * 25)]  # 10000 ticks: more than the pipe holds
    batches = [got[i:i + 4] for i in range(0, len(got), 4)]
    recorder.consume(batches[0], 0)
    time.sleep(0.3)  # let the writer start and take the first block
    os.kill(recorder._proc.pid, signal.SIGSTOP)
    release = threading.Timer(120.0, os.kill, (recorder._proc.pid, signal.SIGCONT))  # were consume to wait
    release.start()
    try:
        walls = []
        for batch in batches[1:]:
            t0 = time.perf_counter()
            recorder.consume(batch, 0)
            walls.append(time.perf_counter() - t0)
    finally:
        release.cancel()
        os.kill(recorder._proc.pid, signal.SIGCONT)
    assert recorder.writer_drops > 0  # the pipe filled while the writer stood still
    # behaviour bounds, wide for a busy machine: a block of 4 ticks packs in well under 1 ms, and
    # no call waited for the stopped writer (that wait would last until the 120 s release)
    assert float(np.median(walls)) < 0.005, float(np.median(walls))
    assert max(walls) < 60.0 and sum(walls) < 100.0, (max(walls), sum(walls))
    recorder.finalize(exit_code=0, reason="test")
    session = read_session(tmp_path / "s")
    assert len(session.ticks) == len(got) - recorder.writer_drops == recorder.ticks
    assert session.meta["faults"]["recorder.writer_drops"] == recorder.writer_drops


def test_a_lossless_recorder_waits_for_its_writer_and_drops_nothing(tmp_path, samples):
    profile, got, lab = samples
    recorder = SessionRecorder(tmp_path / "s", profile, "sim", queue_length=10)
    assert recorder.lossless
    for i in range(0, len(got), 50):
        for s in got[i:i + 50]:
            recorder.write_truth(s.tick, s.time_s, lab.world.last_truth, lab.world.disturbances())
        recorder.consume(got[i:i + 50], 0)
    recorder.finalize(exit_code=0, reason="test")
    session = read_session(tmp_path / "s")
    assert len(session.ticks) == len(got) and recorder.writer_drops == 0


def test_an_agent_session_is_written_on_its_own_loop_the_same_way(tmp_path, samples):
    profile, got, _ = samples
    recorder = SessionRecorder(tmp_path / "a", profile, "agent")
    assert recorder._proc is None and not recorder.lossless
    for i in range(0, len(got), 4):
        recorder.consume(got[i:i + 4], 0)
    recorder.finalize(exit_code=0, reason="test")
    session = read_session(tmp_path / "a")
    assert len(session.ticks) == len(got) == recorder.ticks and session.meta["log_layout"].startswith("chunked")


# -- a SIGKILLed run keeps its log up to the last block ---------------------------------------------

def test_a_sigkilled_recording_process_leaves_a_readable_log(tmp_path):
    folder = tmp_path / "killed"
    script = textwrap.dedent(f"""
        import sys, time
        from labctl.session.recorder import SessionRecorder
        from labctl.sim.experiment import SimulatedLab
        from tests.conftest import load
        profile = load("paper-exp1-adrc", duration_s=60.0)
        recorder = SessionRecorder({str(folder)!r}, profile, "run")
        lab = SimulatedLab(profile, recorder, batch=4)
        for k in range(profile.n_ticks()):
            lab.step(k)
            if k == 1999:
                lab.flush()
                # every block into the writer's pipe, as the daemon's loop pumps every 20 ms (a burst
                # of 2000 simulated ticks outruns the writer's start: the rest waited in the backlog)
                recorder._pump(block=True, stall_s=30.0)
                print("handed", flush=True)
                time.sleep(60)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "handed"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 20  # the writer ends the log when its input closes
        while time.monotonic() < deadline:
            try:
                session = read_session(folder)
                if len(session.ticks) == 2000:
                    break
            except Exception:  # noqa: BLE001 — still being written
                pass
            time.sleep(0.1)
    finally:
        stop_processes([proc])
    session = read_session(folder)
    assert len(session.ticks) == 2000 and session.meta["status"] == "recording"


# -- streaming metrics equal the batch metrics -----------------------------------------------------

def _batch_metrics(t, error, names, leader_of, tick_s, windows, bands, starts_of):
    """The metrics over whole arrays at once (the definition in labctl.metrics' docstring)."""
    end = float(t[-1]) if t.size else 0.0
    windows = clip_windows(list(windows), float(t[-1]) + tick_s if t.size else 0.0, tick_s)

    def signal(err, band, starts):
        rms, mx = {}, {}
        for w in windows:
            sel = (t >= w[0]) & (t < w[1]) & np.isfinite(err)
            rms[window_key(w)] = float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else math.nan
            mx[window_key(w)] = float(np.max(np.abs(err[sel]))) if sel.any() else math.nan
        settling = {}
        kept = [t0 for t0 in starts if t0 <= end] or starts[:1]
        for t0, t1 in zip(kept, [*kept[1:], end + 1e-9]):
            sel = (t >= t0) & (t < t1)
            seg_t, seg_e = t[sel], np.abs(err[sel])
            outside = np.flatnonzero(~(seg_e <= band))
            if not seg_t.size or (outside.size and outside[-1] == seg_t.size - 1):
                settling[f"from {t0:g}s"] = None
            else:
                settling[f"from {t0:g}s"] = 0.0 if not outside.size else float(seg_t[outside[-1] + 1] - t0)
        return rms, mx, settling

    out = []
    for i, name in enumerate(names):
        e = error[:, i, :]
        if leader_of[name] is None:
            out.append([signal(np.hypot(e[:, 0], e[:, 1]), bands[0], [0.0])])
        else:
            s = starts_of.get(name, [0.0])
            out.append([signal(e[:, 0], bands[1], s), signal(e[:, 1], bands[2], s)])
    return out


def _close(a, b) -> bool:
    if a is None or b is None:
        return a is b
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= 1e-12 * max(1.0, abs(b))


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 700),
    seed=st.integers(0, 2**32 - 1),
    cuts=st.lists(st.integers(1, 700), max_size=6),
    windows=st.lists(st.tuples(st.floats(0, 4), st.floats(0, 5)).map(lambda w: (min(w), max(w))), min_size=1,
                     max_size=4),
    starts=st.lists(st.floats(0, 4), min_size=1, max_size=4).map(sorted),
    nan_rate=st.sampled_from([0.0, 0.01, 0.2]),
)
def test_streaming_metrics_equal_the_batch_metrics(n, seed, cuts, windows, starts, nan_rate):
    rng = np.random.default_rng(seed)
    tick_s = 0.005
    names, leader_of = ["L", "F1", "F2"], {"L": None, "F1": "L", "F2": "F1"}
    t = np.arange(n) * tick_s
    error = rng.normal(0.0, 0.05, (n, 3, 2)) * np.exp(-t / 1.5)[:, None, None]
    error[rng.random(error.shape) < nan_rate] = np.nan
    bands = (0.02, 0.03, 0.05)
    starts_of = {"F1": starts, "F2": [0.0]}
    acc = RunMetrics(names, leader_of, tick_s, windows, *bands, starts_of)
    edges = sorted({0, n, *(c for c in cuts if c < n)})
    for a, b in zip(edges, edges[1:]):
        acc.update(t[a:b], error[a:b])
    got = acc.result()
    want = _batch_metrics(t, error, names, leader_of, tick_s, windows, bands, starts_of)
    for robot, expected in zip(got, want):
        for signal_, (rms, mx, settling) in zip(robot.signals, expected):
            assert signal_.rms.keys() == rms.keys() and signal_.settling_s.keys() == settling.keys()
            assert all(_close(signal_.rms[k], rms[k]) and _close(signal_.max_abs[k], mx[k]) for k in rms)
            assert all(_close(signal_.settling_s[k], settling[k]) for k in settling)


# -- a spilled run log: bounded in memory, the same arrays ------------------------------------------

def test_the_run_log_in_memory_stays_bounded_and_spills_the_same_arrays(samples):
    profile, _, lab = samples
    source = lab.log  # 400 ticks held in memory
    small = RunLogBuilder(source.names, source.leader_of, source.controller, source.tick_s, spill_bytes=20_000)
    rows = np.frombuffer(source.rows, dtype=float).reshape(len(source), -1)
    width = RunLogBuilder.WIDTH
    for k in range(3):  # the same 400 ticks three times over: 1200 ticks through a 20 kB window
        for i in range(len(source)):
            small.t.append(source.t[i] + k * 2.0)
            small.rows.extend(rows[i])
            if len(small.rows) >= small._spill_at:
                small._spill()
            assert len(small.rows) * 8 <= 20_000 + width * len(source.names) * 8
    assert small.spilled > 0 and len(small) == 3 * len(source)
    log = small.build()
    assert log.maps and log.t.shape == (1200,) and log.status.dtype == np.int8 and log.saturated.dtype == bool
    whole = source.build()
    assert np.array_equal(log.error[:400], whole.error, equal_nan=True)
    assert np.array_equal(log.status[800:], whole.status) and np.array_equal(log.saturated[400:800], whole.saturated)
    metrics = compute_metrics(log, [(0.0, 6.0)], 0.02, 0.03, 0.05)
    blocks = list(log.blocks(ticks=128))
    assert sum(len(b.t) for b in blocks) == 1200 and run_end_s(log) == pytest.approx(6.0)
    assert metrics == compute_metrics(RunLog(**{**log.__dict__, "maps": ()}), [(0.0, 6.0)], 0.02, 0.03, 0.05)


def test_a_spilled_run_log_saves_and_loads_as_the_same_npz(tmp_path, samples):
    _, _, lab = samples
    source = lab.log
    small = RunLogBuilder(source.names, source.leader_of, source.controller, source.tick_s, spill_bytes=20_000)
    small.t, small.rows = array("d", source.t), array("d", source.rows)
    small._spill()
    spilled, whole = small.build({"profile": "x"}), source.build({"profile": "x"})
    spilled.save_npz(tmp_path / "a.npz")
    back = RunLog.load_npz(tmp_path / "a.npz")
    assert back.meta == whole.meta and back.names == whole.names
    for key in RunLog.ARRAYS:
        assert np.array_equal(getattr(back, key), getattr(whole, key), equal_nan=True), key
        assert getattr(back, key).dtype == getattr(whole, key).dtype
