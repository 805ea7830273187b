"""Shared fixtures: the paper's profiles, loaded from the repository's profiles/ folder."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
from pathlib import Path

import pytest
import yaml

from labctl.profile import Profile, parse_profile

REPO = Path(__file__).resolve().parent.parent
PROFILES = REPO / "profiles"
SYSTEM_TOOLS = {"socat": "a pty pair stands in for /dev/rfcommN", "cc": "builds the C codec harness"}


def pytest_sessionstart(session) -> None:
    """Under CI=true every test must run: a missing system tool stops the suite (elsewhere the
    tests that need it skip and say why)."""
    if os.environ.get("CI") != "true":
        return
    missing = [f"{tool} ({why})" for tool, why in SYSTEM_TOOLS.items() if shutil.which(tool) is None]
    if missing:
        pytest.exit("CI=true but these system tools are missing: " + "; ".join(missing), returncode=3)


def profile_dict(name: str) -> dict:
    return yaml.safe_load((PROFILES / f"{name}.yaml").read_text())


def load(name: str, **overrides) -> Profile:
    data = profile_dict(name)
    data.update(overrides)
    return parse_profile(data, name)


@pytest.fixture
def exp1_dict() -> dict:
    return profile_dict("paper-exp1-adrc")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop_processes(procs) -> None:
    """Terminate child processes, then kill what does not exit within 10 s; always reaps them."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class SampleCollector:
    """A telemetry consumer that keeps every sample (a recorder's input, for tests)."""

    def __init__(self) -> None:
        self.samples: list = []

    def consume(self, samples, dropped) -> None:
        self.samples += samples

    def write_truth(self, *args) -> None:
        pass


@pytest.fixture(scope="module")
def one_second_sim():
    """(profile, samples) of a 1 s simulation of paper-exp1-adrc: every tick's telemetry."""
    from labctl.sim.experiment import SimulatedLab

    profile = load("paper-exp1-adrc", duration_s=1.0)
    sink = SampleCollector()
    lab = SimulatedLab(profile, sink)  # type: ignore[arg-type]
    for k in range(profile.n_ticks()):
        lab.step(k)
    lab.flush()
    return profile, sink.samples
