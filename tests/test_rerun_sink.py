"""Rerun telemetry: a real simulated daemon run saved to .rrd, checked with the Rerun CLI and read
back with ``rerun.chunk.RrdReader``; replay of the RunLog gives the same series; an absent
viewer or a dead writer never blocks the run. No viewer is spawned (no display here)."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from labctl.runtime.assembly import build_drivers
from labctl.runtime.clock import VirtualClock
from labctl.runtime.daemon import EXIT_OK, Daemon
from labctl.telemetry.rerun import RerunTarget, RerunTelemetry, log_runlog
from tests.conftest import load

RERUN_CLI = Path(sys.executable).with_name("rerun")
ESTOP_TICK, CLEAR_TICK = 200, 300


@pytest.fixture(autouse=True)
def _no_analytics(monkeypatch):
    # the SDK and the CLI both stay quiet and offline; inherited by the writer process
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.setenv("CI", "1")


def _profile(**overrides):
    overrides.setdefault("duration_s", 2.0)
    return load("paper-exp1-adrc", **overrides)


def _run(profile, sink, hooks=None):
    """The daemon with the sim drivers on a virtual clock; ``hooks[k](daemon)`` at tick k."""
    clock = VirtualClock()
    source, links, _ = build_drivers(profile, clock)
    daemon = Daemon(profile, clock, source, links, install_signal_handlers=False, telemetry=[sink])
    if hooks:
        daemon._hooks.append(lambda k: hooks[k](daemon) if k in hooks else None)
    return asyncio.run(daemon.run()), daemon


def _read(path: Path) -> dict[str, dict[int, object]]:
    """entity path → {tick: value}; scalars give the list of instances, text logs all lines of a tick."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, dict[int, object]] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "tick" not in names:
            continue
        ticks = batch.column(names.index("tick")).to_pylist()
        column = next((c for c in ("Scalars:scalars", "TextLog:text") if c in names), None)
        if column is None:
            continue
        values = batch.column(names.index(column))
        assert isinstance(values, (pa.ListArray, pa.LargeListArray))
        series = out.setdefault(chunk.entity_path, {})
        for k, v in zip(ticks, values.to_pylist()):
            if column == "TextLog:text":
                series[k] = (series.get(k, "") + "\n" + v[0]).strip()
            else:
                series[k] = v
    return out


def _series(data: dict, profile, robot, quantity: str) -> dict[int, float]:
    """One series of ``_read``'s data: {tick: value} of (robot, quantity)'s instance of
    ``series``, its NaN samples (gaps) left out."""
    from labctl.telemetry.rerun import RunLayout
    from labctl.telemetry.rerun.series import series_groups, series_index

    _, i = series_index(series_groups(RunLayout.from_profile(profile)))[robot, quantity]
    return {k: v[i] for k, v in data["/series"].items() if not np.isnan(v[i])}


def series_index_of(profile, group: str) -> tuple[int, int]:
    """(first instance, first band instance) of a series group of the profile's layout."""
    from labctl.telemetry.rerun import RunLayout
    from labctl.telemetry.rerun.series import series_groups

    g = next(g for g in series_groups(RunLayout.from_profile(profile)) if g.name == group)
    return g.first, g.first + g.quantities.index("+band")


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 2 s simulated run saved by the live sink, with an e-stop and its clearing."""
    profile = _profile()
    path = tmp_path_factory.mktemp("rerun") / "live.rrd"
    mp = pytest.MonkeyPatch()
    mp.setenv("RERUN_ANALYTICS", "0")
    mp.setenv("CI", "1")
    try:
        sink = RerunTelemetry(profile, RerunTarget(mode="save", path=path), queue_length=100_000, max_pending_bytes=256 << 20)
        sink.start()
        hooks = {ESTOP_TICK: lambda d: d.estop("test e-stop"), CLEAR_TICK: lambda d: d.clear_estop("test clear")}
        outcome, _ = _run(profile, sink, hooks)
        assert sink.wait_closed(30), "the writer did not finish"
    finally:
        mp.undo()
    return profile, outcome, sink, path


def test_saved_rrd_passes_rerun_verify(live_run):
    _, outcome, sink, path = live_run
    assert outcome.exit_code == EXIT_OK
    assert sink.writer_exit_code == 0
    assert outcome.telemetry_drops == {"rerun": 0} and sink.drops == 0
    result = _verify(path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "verified without error" in result.stdout + result.stderr


def test_rrd_holds_errors_and_estimates_at_the_right_ticks(live_run):
    profile, outcome, _, path = live_run
    log = outcome.log
    data = _read(path)
    graph = profile.graph()
    n_ticks = len(log.t)
    assert n_ticks == 400
    for name in graph.order:
        i = log.index(name)
        chans = ("x", "y") if name == graph.root else ("d", "alpha")
        for c, suffix in enumerate(chans):
            for prefix, arr in (("e", log.error), ("z", log.z_hat)):
                series = _series(data, profile, name, f"{prefix}_{suffix}")
                expected = {k: float(arr[k, i, c]) for k in range(n_ticks) if np.isfinite(arr[k, i, c])}
                assert len(expected) > 0.9 * n_ticks, (name, prefix, suffix)
                assert series == expected, (name, prefix, suffix)  # bit-for-bit float64, same ticks
        k = n_ticks // 2
        assert _series(data, profile, name, "v")[k] == log.command[k, i, 0]
    follower = graph.followers()[0]
    j = log.index(follower)
    assert _series(data, profile, follower, "d")[100] == log.measurement[100, j, 0]
    assert _series(data, profile, follower, "alpha_ref")[100] == log.reference[100, j, 1]
    assert set(_series(data, profile, None, "lateness_ms")) == set(range(n_ticks))
    band = profile.metrics.distance_band_m
    assert _series(data, profile, None, "+band")[100] == profile.metrics.position_band_m
    _, plus = series_index_of(profile, "errors/distance")
    assert data["/series"][100][plus] == band and data["/series"][100][plus + 1] == -band


def test_safety_events_are_text_log_entries_at_their_tick(live_run):
    _, outcome, _, path = live_run
    events = _read(path)["/events"]
    assert outcome.events, "the e-stop should have produced events"
    for e in outcome.events:
        assert e.tick in events and e.kind in events[e.tick]
    assert any("estop" in text for k, text in events.items() if k == ESTOP_TICK)
    assert any("clear" in text for k, text in events.items() if k == CLEAR_TICK)


def test_replay_of_the_runlog_gives_the_same_series_as_live(live_run, tmp_path):
    import rerun as rr

    profile, outcome, _, live_path = live_run
    path = tmp_path / "replay.rrd"
    stream = rr.RecordingStream("labctl-replay-test")
    stream.save(path)
    t0 = time.perf_counter()
    n = log_runlog(stream, outcome.log, profile, outcome.events)
    elapsed = time.perf_counter() - t0
    stream.flush()
    stream.disconnect()
    assert n == len(outcome.log.t)
    assert elapsed < 5.0
    assert _verify(path).returncode == 0
    live, replay = _read(live_path), _read(path)
    from labctl.telemetry.rerun import RunLayout
    from labctl.telemetry.rerun.series import series_groups

    timing = next(g for g in series_groups(RunLayout.from_profile(profile)) if g.name == "timing")
    untimed = slice(0, timing.first)  # a RunLog has no tick timing: NaN in the replay
    assert set(replay["/series"]) == set(live["/series"])
    for k, values in live["/series"].items():
        assert np.array_equal(replay["/series"][k][untimed], values[untimed], equal_nan=True), k
        assert np.isnan(replay["/series"][k][timing.first:]).all(), k
    for p in ("/events", "/arena/robots", "/arena/trails"):
        assert (p in replay) == (p in live), p


def test_absent_viewer_never_blocks_the_caller(tmp_path):
    profile = _profile(duration_s=1.0)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    sink = RerunTelemetry(profile, RerunTarget(mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy"),
                          flush_timeout_s=0.5, disconnect_timeout_s=1.0)
    timings: dict[str, list[float]] = {"start": [], "consume": [], "close": []}

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timings[name].append(time.perf_counter() - t0)
        return wrapper

    sink.start = timed("start", sink.start)
    sink.consume = timed("consume", sink.consume)
    sink.close = timed("close", sink.close)
    sink.start()
    outcome, _ = _run(profile, sink)
    assert outcome.exit_code == EXIT_OK
    assert outcome.stats.ticks == 200
    assert timings["consume"] and len(timings["close"]) == 1
    for name, values in timings.items():
        assert max(values) < 0.5, (name, max(values))
    # the writer gives up on the viewer by itself, bounded (flush + disconnect timeouts)
    t0 = time.monotonic()
    assert sink.wait_closed(30)
    assert time.monotonic() - t0 < 10.0


def test_a_dead_writer_costs_drops_not_ticks(tmp_path):
    profile = _profile(duration_s=1.0)
    sink = RerunTelemetry(profile, RerunTarget(mode="save", path=tmp_path / "dead.rrd"))
    sink.start()

    def kill(_daemon):
        sink._proc.kill()
        sink._proc.wait(10)

    outcome, _ = _run(profile, sink, {50: kill, 51: lambda d: time.sleep(0.05)})
    assert outcome.exit_code == EXIT_OK
    assert outcome.stats.ticks == 200
    assert sink.writer_dead
    assert sink.send_drops > 0
    assert sink.samples_sent + sink.send_drops + sink.hub_drops == 200


def test_target_validation():
    with pytest.raises(ValidationError, match="needs a path"):
        RerunTarget(mode="save")
    with pytest.raises(ValidationError, match="rerun\\+http"):
        RerunTarget(mode="connect", url="http://localhost:9876")
    with pytest.raises(ValidationError):
        RerunTarget(mode="teleport")
    t = RerunTarget(mode="serve", port=9877, path=Path("x.rrd"))
    assert "9877" in t.describe() and "x.rrd" in t.describe()
    assert RerunTarget(mode="connect").url == "rerun+http://127.0.0.1:9876/proxy"


class _WithFaults(RerunTelemetry):
    """The live sink, fed samples whose fault totals grow every 50 ticks (as the daemon sets them)."""

    def consume(self, samples, dropped):
        def faults(k):
            if k % 50:
                return None
            n = k // 50
            totals = {"link.R1.dropped_backpressure": 2 * n, "pose_source.stale": n}
            if n >= 3:
                totals["safety.geofence"] = 1  # a key that appears during the run
            return totals

        super().consume([s._replace(faults=faults(s.tick)) for s in samples], dropped)


def test_fault_totals_are_instances_of_one_faults_entity(tmp_path):
    from rerun.chunk import RrdReader

    profile = _profile(duration_s=1.0)
    path = tmp_path / "faults.rrd"
    sink = _WithFaults(profile, RerunTarget(mode="save", path=path), queue_length=100_000)
    sink.start()
    outcome, _ = _run(profile, sink)
    assert outcome.exit_code == EXIT_OK
    assert sink.wait_closed(30) and sink.writer_exit_code == 0
    assert _verify(path).returncode == 0
    data = _read(path)
    # instances in order of first appearance; a key keeps its instance
    assert data["/faults"] == {0: [0.0, 0.0], 50: [2.0, 1.0], 100: [4.0, 2.0], 150: [6.0, 3.0, 1.0]}
    names = [c.to_record_batch() for c in RrdReader(path).stream() if c.entity_path == "/faults" and c.is_static]
    legend = names[-1].column(names[-1].schema.names.index("SeriesLines:names")).to_pylist()[0]
    assert legend == ["link.R1.dropped_backpressure", "pose_source.stale", "safety.geofence"]


def _views(node):
    import rerun.blueprint as rrb

    for child in getattr(node, "contents", None) or []:
        if isinstance(child, rrb.View):
            yield child
        else:
            yield from _views(child)


def _chain(n: int):
    """A layout of ``n`` robots, a chain behind R1, on the paper profile's path."""
    from labctl.telemetry.rerun import RunLayout

    layout = RunLayout.from_profile(_profile())
    names = tuple(f"R{i}" for i in range(1, n + 1))
    return RunLayout(names=names, leader_of={m: (None if i == 0 else names[i - 1]) for i, m in enumerate(names)},
                     root="R1", front_point_l=0.05, tick_s=0.005, geofence=None,
                     reference_path=layout.reference_path, duration_s=10.0)


def test_blueprint_has_one_faults_time_series_view():
    import rerun.blueprint as rrb

    from labctl.telemetry.rerun import RunLayout, make_blueprint

    found = [v for v in _views(make_blueprint(RunLayout.from_profile(_profile())).root_container) if v.name == "faults"]
    assert len(found) == 1 and isinstance(found[0], rrb.TimeSeriesView)
    assert found[0].contents == ["+ /faults"]


@pytest.mark.parametrize("robots", [3, 12])
def test_every_time_series_view_shows_a_bounded_trailing_window(robots):
    import rerun.blueprint as rrb

    from labctl.telemetry.rerun import make_blueprint
    from labctl.telemetry.rerun.blueprint import WINDOW_S

    layout = _chain(robots)
    views = [v for v in _views(make_blueprint(layout).root_container) if isinstance(v, rrb.TimeSeriesView)]
    assert len(views) > robots
    for view in views:
        ranges = _ranges(view)
        assert set(ranges) == {"control_time", "wall_time", "tick"}, view.name
        assert ranges["control_time"] == (-round(WINDOW_S * 1e9), 0), view.name
        assert ranges["wall_time"] == (-round(WINDOW_S * 1e9), 0), view.name
        assert ranges["tick"] == (-round(WINDOW_S / layout.tick_s), 0), view.name


def _ranges(view) -> dict[str, tuple[int, int]]:
    """timeline → (start, end) of a view's visible time ranges, both relative to the cursor
    (fails on any other boundary kind: an unbounded view would draw the whole run)."""
    ranges = view.properties["VisibleTimeRanges"].ranges
    arrow = ranges.as_arrow_array().field("range")
    for side in ("start", "end"):
        union = arrow.field(side)
        kinds = {union.type.field(union.type.type_codes.index(code)).name for code in union.type_codes.to_pylist()}
        assert kinds == {"CursorRelative"}, (view.name, side, kinds)
    return {r["timeline"]: (r["range"]["start"], r["range"]["end"]) for r in ranges.as_arrow_array().to_pylist()}


def test_a_12_robot_layout_keeps_one_series_entity_and_gives_each_robot_its_tab():
    from labctl.telemetry.rerun import make_blueprint
    from labctl.telemetry.rerun.series import SERIES, series_groups, series_index, series_values

    small, big = series_groups(_chain(3)), series_groups(_chain(12))
    assert [g.name for g in small] == [g.name for g in big]  # the same views at any count
    total = sum(len(g.labels) for g in big)
    index = series_index(big)
    distance = next(g for g in big if g.name == "errors/distance")
    assert index["R12", "e_d"] == ("errors/distance", distance.first + 10)
    assert index["R1", "z_x"][0] == "estimates/channel_1"
    rows = np.arange(2 * _chain(12).width, dtype=float).reshape(2, -1)
    assert series_values(big, rows).shape == (2, total)
    tabs = make_blueprint(_chain(12)).root_container.contents[1].contents
    assert [t.name for t in tabs] == ["All robots", *(f"R{i}" for i in range(1, 13))]
    assert all(v.contents == [f"+ /{SERIES}"] for v in tabs[0].contents[:-1])
    r7 = {v.name: v for v in tabs[7].contents}
    view = r7[f"R7: {distance.title}"]
    mask = distance.visible(total, "R7")  # R7's line and the bands, nothing else
    shown = [i for i, on in enumerate(mask) if on]
    assert shown == [distance.first + 5, distance.first + 11, distance.first + 12]
    (visualizer,) = view.visualizer_overrides.values()
    assert repr(mask).replace(" ", "") in repr(visualizer).replace(" ", "").replace("\n", "")


def test_arena_is_zoomed_to_the_run():
    from labctl.telemetry.rerun import RunLayout

    layout = RunLayout.from_profile(_profile())
    (x0, x1), (y0, y1) = layout.arena_bounds()
    (gx0, gx1), (gy0, gy1) = layout.geofence
    assert (x1 - x0) * (y1 - y0) < 0.5 * (gx1 - gx0) * (gy1 - gy0)  # well inside the geofence
    pts = np.vstack([layout.reference_path, np.array(layout.initial_xy)])
    assert (pts[:, 0] >= x0).all() and (pts[:, 0] <= x1).all() and (pts[:, 1] >= y0).all() and (pts[:, 1] <= y1).all()


def test_every_thread_of_the_writer_is_niced(tmp_path):
    """The SDK's own threads (encoder, file, gRPC) run at the writer's niceness too: Linux nice
    is per thread, so it is set before any of them exists."""
    from labctl.telemetry.rerun.child import WRITER_NICE

    profile = _profile(duration_s=1.0)
    sink = RerunTelemetry(profile, RerunTarget(mode="save", path=tmp_path / "n.rrd"))
    sink.start()
    try:
        pid = sink._proc.pid
        base = os.getpriority(os.PRIO_PROCESS, 0)
        deadline = time.monotonic() + 20
        nices: list[int] = []
        while time.monotonic() < deadline:  # until the SDK has started its threads
            tasks = Path(f"/proc/{pid}/task")
            nices = [int((t / "stat").read_text().rsplit(")", 1)[1].split()[16]) for t in tasks.iterdir()]
            if len(nices) > 2:
                break
            time.sleep(0.1)
        assert len(nices) > 2, "the writer started no SDK threads"
        assert all(n >= min(base + WRITER_NICE, 19) for n in nices), nices
    finally:
        sink.close()
        assert sink.wait_closed(30)
