"""The daemon's lifecycle under faults: signals in every phase, peers that never open or never
close, fault totals. In-process runs use fakes at the hardware boundary only (a link whose
``open`` or ``close`` never returns); the CLI runs are real child processes with real signals."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from labctl.drivers.mock import RecordingLink, ScriptedPoseSource
from labctl.runtime.clock import RealTimeClock, VirtualClock
from labctl.runtime.daemon import (
    EXIT_OK,
    EXIT_SIGINT,
    EXIT_SIGTERM,
    Daemon,
)
from labctl.runtime.ports import LinkHealth
from labctl.runtime.shutdown import SHUTDOWN_BUDGET_S
from tests.conftest import load, profile_dict, stop_processes

ENV = {**os.environ, "RERUN": "off", "PYTHONUNBUFFERED": "1"}


class HangingOpenLink(RecordingLink):
    """A link whose ``open`` never returns (a port that never answers)."""

    async def open(self) -> None:
        await asyncio.Event().wait()


class HangingCloseLink(RecordingLink):
    """A link whose ``close`` never returns (a peer that stops answering at the end)."""

    async def close(self) -> None:
        self.stops.append(None)
        await asyncio.Event().wait()


class CountingLink(RecordingLink):
    """A link that reports fault counters like a real adapter."""

    def __init__(self, robot: str) -> None:
        super().__init__(robot)
        self.crc = 0

    def send(self, command) -> None:
        super().send(command)
        self.crc += 1

    def fault_counts(self) -> dict[str, int]:
        return {"rx_crc": self.crc, "never": 0}


def _daemon(profile, clock, links=None, script=None, **kwargs) -> Daemon:
    poses = profile.initial_poses()
    source = ScriptedPoseSource(script or (lambda k: poses), clock)
    links = links or {name: RecordingLink(name) for name in profile.graph().order}
    return Daemon(profile, clock, source, links, **kwargs)


def _signal_after(delay_s: float, sig: int) -> None:
    asyncio.get_running_loop().call_later(delay_s, os.kill, os.getpid(), sig)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, EXIT_SIGINT), (signal.SIGTERM, EXIT_SIGTERM)])
def test_signal_while_a_link_hangs_in_open_ends_the_run_at_once(sig, code):
    profile = load("paper-exp1-adrc", duration_s=5.0)
    links = {name: RecordingLink(name) for name in profile.graph().order}
    links["R2"] = HangingOpenLink("R2")
    with RealTimeClock() as clock:
        daemon = _daemon(profile, clock, links)

        async def main():
            _signal_after(0.2, sig)
            started = time.monotonic()
            outcome = await daemon.run()
            return outcome, time.monotonic() - started

        outcome, took = asyncio.run(main())
    assert outcome.exit_code == code, outcome.reason
    assert outcome.stats is None  # nothing ticked, nothing moved
    assert all(not c or c.stop for link in links.values() for c in link.commands)
    assert took < 0.2 + 0.5 + 1.0, took  # 0.5 s is the promise; the margin is for a busy machine


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, EXIT_SIGINT), (signal.SIGTERM, EXIT_SIGTERM)])
def test_signal_during_preflight_ends_the_run_at_once(sig, code):
    drivers = {**profile_dict("paper-exp1-adrc").get("drivers", {}), "preflight_timeout_s": 30.0}
    profile = load("paper-exp1-adrc", duration_s=5.0, drivers=drivers)
    poses = profile.initial_poses()
    with RealTimeClock() as clock:
        daemon = _daemon(profile, clock, script=lambda k: {n: p for n, p in poses.items() if n != "R1"})

        async def main():
            _signal_after(0.3, sig)
            started = time.monotonic()
            outcome = await daemon.run()
            return outcome, time.monotonic() - started

        outcome, took = asyncio.run(main())
    assert outcome.exit_code == code, outcome.reason
    assert took < 0.3 + 0.5 + 1.0, took


def test_a_link_that_never_closes_cannot_hold_the_shutdown():
    profile = load("paper-exp1-adrc", duration_s=0.5)
    links = {name: RecordingLink(name) for name in profile.graph().order}
    links["R1"] = HangingCloseLink("R1")
    links["R3"] = HangingCloseLink("R3")
    clock = VirtualClock()
    daemon = _daemon(profile, clock, links)
    started = time.monotonic()
    outcome = asyncio.run(daemon.run())
    took = time.monotonic() - started
    assert outcome.exit_code == EXIT_OK
    assert "link R1: did not close before" in outcome.reason and "link R3: did not close" in outcome.reason
    assert links["R2"].closed_with_stop  # the well-behaved link still closed
    assert all(link.stops for link in links.values())  # every robot got its stop first
    assert took < SHUTDOWN_BUDGET_S + 1.5, took


def test_a_second_signal_while_closing_abandons_what_has_not_closed():
    """SIGTERM, then SIGINT while a link hangs in close: the run ends at once, not after the budget."""
    profile = load("paper-exp1-adrc", duration_s=30.0)
    links = {name: RecordingLink(name) for name in profile.graph().order}
    links["R1"] = HangingCloseLink("R1")
    with RealTimeClock() as clock:
        daemon = _daemon(profile, clock, links)

        async def main():
            _signal_after(0.5, signal.SIGTERM)
            _signal_after(0.6, signal.SIGINT)
            started = time.monotonic()
            outcome = await daemon.run()
            return outcome, time.monotonic() - started

        outcome, took = asyncio.run(main())
    assert outcome.exit_code == EXIT_SIGTERM  # the first reason wins
    assert "link R1: did not close before a second stop request" in outcome.reason
    assert took < 0.5 + SHUTDOWN_BUDGET_S - 0.1, took  # the budget alone would take at least this
    assert links["R1"].stops  # its robot got the stop command before the close began


def test_sigterm_while_waiting_for_an_agreed_start_time():
    profile = load("paper-exp1-adrc", duration_s=5.0)
    with RealTimeClock() as clock:
        daemon = _daemon(profile, clock, start_at=lambda: clock.now() + 60.0)

        async def main():
            _signal_after(0.5, signal.SIGTERM)
            started = time.monotonic()
            outcome = await daemon.run()
            return outcome, time.monotonic() - started

        outcome, took = asyncio.run(main())
    assert outcome.exit_code == EXIT_SIGTERM
    assert took < 0.5 + 0.5 + 1.0, took


def test_fault_counts_reach_the_outcome_and_the_telemetry():
    profile = load("paper-exp1-adrc", duration_s=2.0)
    links = {name: CountingLink(name) for name in profile.graph().order}
    seen: list[dict] = []

    class Sink:
        name = "probe"
        queue_length = 10_000

        def consume(self, samples, dropped):
            seen.extend(s.faults for s in samples if s.faults is not None)

        def close(self):
            pass

    clock = VirtualClock()
    daemon = _daemon(profile, clock, links, telemetry=[Sink()])
    outcome = asyncio.run(daemon.run())
    assert outcome.exit_code == EXIT_OK
    ticks = outcome.stats.ticks
    for name in links:
        assert outcome.faults[f"link.{name}.rx_crc"] == links[name].crc > 0
    assert not any(key.endswith(".never") for key in outcome.faults)  # zero counts left out
    assert 2 <= len(seen) <= ticks  # about twice a second, never every tick
    assert all(seen[i]["link.R1.rx_crc"] <= seen[i + 1]["link.R1.rx_crc"] for i in range(len(seen) - 1))


def test_unreadable_fault_counters_are_counted_not_raised():
    profile = load("paper-exp1-adrc", duration_s=0.2)

    class Broken(RecordingLink):
        def fault_counts(self):
            raise RuntimeError("device gone")

    links = {name: RecordingLink(name) for name in profile.graph().order}
    links["R2"] = Broken("R2")
    outcome = asyncio.run(_daemon(profile, VirtualClock(), links).run())
    assert outcome.exit_code == EXIT_OK
    assert outcome.faults["link.R2.fault_counts_unreadable"] == 1


# -- the CLI as a real child process -----------------------------------------------------------


def _profile_file(tmp_path: Path, **changes) -> Path:
    data = profile_dict("paper-exp1-adrc")
    for key, value in changes.items():
        data[key] = value
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _start(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "labctl", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )


def _wait_for(proc: subprocess.Popen, path: Path, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.05)


def _session(out: Path) -> Path:
    (folder,) = [p for p in out.iterdir() if p.is_dir()]
    return folder


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_labctl_run_honours_a_signal_in_preflight(tmp_path, sig, code):
    """R1 is never tracked, so pre-flight would wait 30 s; the signal ends it at once."""
    data = profile_dict("paper-exp1-adrc")
    poses = {r["name"]: r["initial_pose"] for r in data["robots"] if r["name"] != "R1"}
    path = _profile_file(
        tmp_path,
        drivers={"pose_source": {"driver": "mock", "poses": poses}, "default_link": {"driver": "mock"},
                 "preflight_timeout_s": 30.0},
    )
    out = tmp_path / "out"
    proc = _start(["run", str(path), "--out", str(out), "--no-keyboard", "--no-realtime-priority",
                   "--keep-cpu-awake", "off"])
    try:
        _wait_for(proc, out)
        time.sleep(1.0)  # well inside pre-flight
        assert proc.poll() is None
        sent = time.monotonic()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - sent
    finally:
        stop_processes([proc])
    assert proc.returncode == code, err
    assert "Traceback" not in err
    assert took < 10.0, took  # the process, interpreter teardown included, on a busy machine
    meta = json.loads((_session(out) / "session.json").read_text())
    assert meta["exit_code"] == code
    assert meta["status"] == "interrupted"
    assert meta["stop_latency_s"] < 0.5  # the promise: honoured within 0.5 s
    assert meta["shutdown_s"] < 2.0  # and everything closed within 2 s


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("after_s", [0.3, 1.2])
def test_labctl_run_signal_before_the_loop_starts_exits_with_its_code_without_traceback(tmp_path, sig, code, after_s):
    """A signal during start-up (imports, profile, session, drivers) is still a clean 130/143."""
    proc = _start(["run", "paper-exp1-adrc", "--out", str(tmp_path / "out"), "--no-keyboard",
                   "--no-realtime-priority", "--keep-cpu-awake", "off"])
    try:
        time.sleep(after_s)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        stop_processes([proc])
    assert proc.returncode == code, err
    assert "Traceback" not in err


def test_labctl_run_reports_fault_totals_in_the_table_and_the_session(tmp_path):
    """A pose source sending NaN for a body: rejections are totalled at the end and in session.json."""
    data = profile_dict("paper-exp1-adrc")
    poses = {r["name"]: r["initial_pose"] for r in data["robots"]}
    poses["R9"] = [0.0, 0.0, 0.0]  # a body the profile does not know: rejected every frame
    path = _profile_file(tmp_path, drivers={"pose_source": {"driver": "mock", "poses": poses},
                                            "default_link": {"driver": "mock"}})
    out = tmp_path / "out"
    proc = _start(["run", str(path), "--duration", "1", "--out", str(out), "--no-keyboard",
                   "--no-realtime-priority", "--keep-cpu-awake", "off"])
    try:
        stdout, err = proc.communicate(timeout=60)
    finally:
        stop_processes([proc])
    assert proc.returncode == 0, err
    assert "Faults" in stdout and "unknown_body" in stdout, stdout
    meta = json.loads((_session(out) / "session.json").read_text())
    key = "safety.unknown_body"
    assert meta["faults"][key] >= 150, meta["faults"]  # ~200 frames in 1 s, each rejected
