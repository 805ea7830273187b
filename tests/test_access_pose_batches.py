"""Turning access control on turns pose batches off (``labctl/<lab>/poses/*`` is granted to no
one but the supervisor): both install paths set ``POSE_BATCHES_OFF`` in the run's shared dict."""

from __future__ import annotations

import pytest
import yaml
from labctl.drivers.zenoh_bus.pose_source import POSE_BATCHES_OFF

from labctl.agents.access import install_agent_access, install_supervisor_access
from labctl.profile import parse_profile
from tests.conftest import PROFILES
from tests.test_e2e_access import PASSWORDS, access_section


def _profile(access: bool):
    data = yaml.safe_load((PROFILES / "zenoh-agents-exp1-adrc.yaml").read_text())
    if access:
        data.setdefault("agents", {})["access_control"] = access_section()
    return parse_profile(data)


@pytest.fixture
def passwords(monkeypatch):
    for name, value in PASSWORDS.items():
        monkeypatch.setenv(name, value)


def test_supervisor_access_turns_pose_batches_off(passwords):
    shared: dict = {}
    secret = install_supervisor_access(_profile(True), shared, in_memory=True)
    try:
        assert secret is not None
        assert shared.get(POSE_BATCHES_OFF) is True
    finally:
        secret.close()


def test_agent_access_turns_pose_batches_off(passwords):
    shared: dict = {}
    assert install_agent_access(_profile(True), shared, "R1")
    assert shared.get(POSE_BATCHES_OFF) is True


def test_without_access_control_pose_batches_stay_on(passwords):
    shared: dict = {}
    assert install_supervisor_access(_profile(False), shared) is None
    assert not install_agent_access(_profile(False), shared, "R1")
    assert POSE_BATCHES_OFF not in shared
