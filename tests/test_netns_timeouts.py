"""labctl.tools.netns when ``ip`` hangs (the kernel's rtnl lock held by a namespace being torn
down): a stand-in ``ip`` first on PATH that never answers. Calls fail with the package's own
error naming the command, and cleanup goes on instead of stopping halfway."""

from __future__ import annotations

import os

import pytest

from labctl.tools import netns


@pytest.fixture
def hanging_ip(tmp_path, monkeypatch):
    stand_in = tmp_path / "ip"
    stand_in.write_text("#!/bin/sh\nexec sleep 30\n")
    stand_in.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setattr(netns, "IP_TIMEOUT_S", 0.3)
    return stand_in


def test_an_ip_call_that_never_answers_is_a_netns_error(hanging_ip):
    with pytest.raises(netns.NetnsUnavailable, match=r"ip link set x down: no answer within 0.3 s"):
        netns._ip("link", "set", "x", "down")


def test_cleanup_goes_on_when_ip_does_not_answer(hanging_ip):
    assert netns._pids_in("labctl-ns-test") == []
    netns.remove_namespace("labctl-ns-test")  # returns (warned), nothing raised
