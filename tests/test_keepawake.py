"""CPU keep-awake spinners: idle policy, pinned with the tick thread, never outliving their parent."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from labctl.runtime.keepawake import CpuKeepAwake, KeepAwakeMode, hypervisor_present, wanted


def _policy_and_affinity(pid: int) -> tuple[int, set[int]]:
    return os.sched_getscheduler(pid), os.sched_getaffinity(pid)


def _wait_for(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_one_idle_spinner_on_the_tick_cpu_caller_pinned_then_restored():
    before = os.sched_getaffinity(0)
    with CpuKeepAwake() as awake:
        (cpu,) = awake.cpus
        assert cpu == max(before)
        assert os.sched_getaffinity(0) == {cpu}  # the calling (tick) thread runs where the spinner spins
        (proc,) = awake.procs
        assert _wait_for(lambda: _policy_and_affinity(proc.pid) == (os.SCHED_IDLE, {cpu})), _policy_and_affinity(proc.pid)
        assert proc.poll() is None
    assert proc.returncode is not None
    assert os.sched_getaffinity(0) == before


def test_spinners_on_every_cpu_without_pinning():
    before = os.sched_getaffinity(0)
    with CpuKeepAwake(sorted(before), pin_caller=False) as awake:
        assert os.sched_getaffinity(0) == before
        expected = {proc.pid: {cpu} for proc, cpu in zip(awake.procs, sorted(before))}
        assert _wait_for(lambda: all(_policy_and_affinity(pid) == (os.SCHED_IDLE, a) for pid, a in expected.items()))
        procs = list(awake.procs)
    assert all(proc.returncode is not None for proc in procs)


def test_spinners_exit_when_their_parent_is_killed(tmp_path: Path):
    """A parent killed with SIGKILL (no cleanup at all) leaves no spinner behind."""
    pids_file = tmp_path / "pids"
    script = textwrap.dedent(
        f"""
        import time
        from pathlib import Path
        from labctl.runtime.keepawake import CpuKeepAwake
        awake = CpuKeepAwake([0], pin_caller=False).start()
        Path({str(pids_file)!r}).write_text(" ".join(str(p.pid) for p in awake.procs))
        time.sleep(60)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script])
    try:
        assert _wait_for(lambda: pids_file.exists() and pids_file.read_text().strip() != "")
        (spinner,) = (int(p) for p in pids_file.read_text().split())
        assert os.path.exists(f"/proc/{spinner}")
    finally:
        parent.kill()
        parent.wait()

    def gone() -> bool:
        try:
            state = Path(f"/proc/{spinner}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return True
        return state == "Z"  # exited; reaped by init

    assert _wait_for(gone, 5.0)


def test_auto_follows_the_hypervisor_flag(tmp_path: Path):
    vm = tmp_path / "vm"
    vm.write_text("processor\t: 0\nflags\t\t: fpu vme de pse hypervisor lahf_lm\n")
    metal = tmp_path / "metal"
    metal.write_text("processor\t: 0\nflags\t\t: fpu vme de pse lahf_lm\n")
    assert hypervisor_present(vm) and not hypervisor_present(metal)
    assert not hypervisor_present(tmp_path / "missing")
    assert wanted(KeepAwakeMode.on) and not wanted(KeepAwakeMode.off)
    assert wanted(KeepAwakeMode.auto) == hypervisor_present()


def _spinners_of(parent: int) -> list[int]:
    """Live keep-awake spinners started by process ``parent``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"labctl.runtime.keepawake" in argv and argv[-2:-1] == [str(parent).encode()]:
            found.append(int(entry.name))
    return found


@pytest.mark.parametrize("mode", ["on", "off"])
def test_cli_run_starts_and_stops_spinners_as_asked(tmp_path: Path, mode: str):
    daemon = subprocess.Popen(
        [sys.executable, "-m", "labctl", "run", "paper-exp1-adrc", "--duration", "1.5", "--out", str(tmp_path),
         "--no-keyboard", "--no-realtime-priority", "--keep-cpu-awake", mode],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "RERUN_ANALYTICS": "0"},
    )
    seen: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while daemon.poll() is None and time.monotonic() < deadline:
            seen = seen or _spinners_of(daemon.pid)
            time.sleep(0.05)
        _, stderr = daemon.communicate(timeout=60)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait()
    assert daemon.returncode == 0, stderr
    assert ("kept awake by a SCHED_IDLE spinner" in stderr) == (mode == "on")
    assert bool(seen) == (mode == "on")
    assert _spinners_of(daemon.pid) == []
