"""scripts/setup.sh: an optional system tool that cannot be installed never fails the main job."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from tests.conftest import REPO

HELPER = "source <(sed -n '/^install_system_tool()/,/^}/p' scripts/setup.sh)\n"


def _stub(bin_dir: Path, name: str, body: str) -> None:
    path = bin_dir / name
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)


def test_apt_lock_held_warns_and_goes_on(tmp_path):
    """apt-get failing as it does when another process holds the dpkg lock (exit 100)."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "calls"
    _stub(bin_dir, "apt-get", f'echo "$@" >> {calls}\necho "E: Could not get lock /var/lib/dpkg/lock-frontend" >&2\nexit 100\n')
    _stub(bin_dir, "id", 'echo 0\n')  # as root, so the install is attempted
    script = "set -euo pipefail\n" + HELPER + "install_system_tool labctl-test-tool labctl-test-package\necho survived\n"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "LABCTL_APT_RETRY_S": "0"}
    proc = subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "survived" in proc.stdout
    assert "attempt 3 of 3" in proc.stderr and "will be skipped" in proc.stderr
    assert calls.read_text().count("update") == 3  # retried, with a lock timeout each time
    assert "DPkg::Lock::Timeout" in calls.read_text()


def test_present_tool_is_not_reinstalled(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    calls = tmp_path / "calls"
    _stub(bin_dir, "apt-get", f'echo "$@" >> {calls}\nexit 0\n')
    script = "set -euo pipefail\n" + HELPER + "install_system_tool sh sh\n"
    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"}
    proc = subprocess.run(["bash", "-c", script], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert not calls.exists()
