"""Shared fixtures: the paper's profiles, loaded from the repository's profiles/ folder."""

from __future__ import annotations

import socket
import subprocess
from pathlib import Path

import pytest
import yaml

from labctl.profile import Profile, parse_profile

REPO = Path(__file__).resolve().parent.parent
PROFILES = REPO / "profiles"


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
