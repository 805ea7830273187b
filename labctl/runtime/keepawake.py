"""Keep a virtual machine's CPUs from halting between ticks: one SCHED_IDLE spinner per CPU.

Why: in a KVM guest, an idle vCPU executes HLT and the host deschedules its thread; the
next timer interrupt must wait until the host runs that thread again. On a busy host that
wait is 10–60 ms now and then, so a 5 ms loop that sleeps between ticks misses deadlines in
bursts although it needs < 1 % of a core. A vCPU that always has something to run never
halts. The spinners run at SCHED_IDLE (the weakest policy Linux has: any other task,
including the daemon at SCHED_FIFO or SCHED_OTHER, preempts them at once), so they only
fill CPU time no other task wants.

On this project's 2-vCPU Firecracker VM (``benchmarks/bench_missed.py``, 60 s runs,
SCHED_FIFO): missed ticks 20 and 19 without spinners, 3 and 0 with them; lateness p99 124 and
7 µs without, 2 µs with. On bare metal there is nothing to gain: ``auto`` starts spinners only
when the CPU reports a hypervisor.

Each spinner pins itself to one CPU and exits when its parent does (PR_SET_PDEATHSIG, and a
parent check every few milliseconds), so a killed daemon leaves none behind.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
from enum import Enum
from pathlib import Path


class KeepAwakeMode(str, Enum):
    """auto: spinners only in a virtual machine; on: always; off: never."""

    auto = "auto"
    on = "on"
    off = "off"


_PR_SET_PDEATHSIG = 1


def hypervisor_present(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """True when the CPU flags include ``hypervisor`` (running in a virtual machine)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    return any(line.startswith("flags") and " hypervisor" in line for line in text.splitlines())


def wanted(mode: KeepAwakeMode) -> bool:
    """Whether ``mode`` asks for spinners on this machine."""
    return mode == KeepAwakeMode.on or (mode == KeepAwakeMode.auto and hypervisor_present())


def start_if_wanted(mode: KeepAwakeMode | str) -> CpuKeepAwake | None:
    """Spinners started if ``mode`` asks for them on this machine, else None."""
    return CpuKeepAwake().start() if wanted(KeepAwakeMode(mode)) else None


class CpuKeepAwake:
    """One SCHED_IDLE spinner process per CPU this process may run on. A context manager."""

    def __init__(self, cpus: list[int] | None = None) -> None:
        self.cpus = sorted(os.sched_getaffinity(0)) if cpus is None else list(cpus)
        self.procs: list[subprocess.Popen] = []

    def start(self) -> CpuKeepAwake:
        parent = str(os.getpid())
        for cpu in self.cpus:
            self.procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "labctl.runtime.keepawake", str(cpu), parent],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        return self

    def stop(self) -> None:
        """Terminate and reap every spinner."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs:
            proc.wait()
        self.procs = []

    def __enter__(self) -> CpuKeepAwake:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _spin(cpu: int, parent: int) -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    except (OSError, AttributeError):
        pass  # the parent check below still ends the spinner
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    getppid = os.getppid
    while getppid() == parent:
        for _ in range(50_000):  # a few ms between parent checks
            pass


if __name__ == "__main__":
    _spin(int(sys.argv[1]), int(sys.argv[2]))
