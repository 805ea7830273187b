"""Keep the tick's virtual CPU from halting between ticks: a SCHED_IDLE spinner on its CPU.

Why: in a KVM guest, an idle vCPU executes HLT and the host deschedules its thread; the
next timer interrupt must wait until the host runs that thread again. On a busy host that
wait is 5–60 ms now and then, so a 5 ms loop that sleeps between ticks misses deadlines in
bursts although it needs < 2 % of a core. A vCPU that always has something to run never
halts. The spinner runs at SCHED_IDLE (the weakest policy Linux has: any other task,
including the daemon at SCHED_FIFO or SCHED_OTHER, preempts it at once), so it only fills
CPU time no other task wants. The tick thread is pinned to the spinner's CPU; the other CPUs
stay free to halt, which matters: spinning on *every* vCPU made the host take more time
from the VM (steal 200–230 ms per minute instead of 0–10) and missed about as many ticks.

On this project's 2-vCPU Firecracker VM (``benchmarks/bench_missed.py``, 60 s runs under
SCHED_FIFO, alternating): missed ticks 0, 2, 2 with the spinner vs 39, 31 without (an hour
later, on a busier host: 7, 6 vs 6 — the rest is not halting). On bare metal there is nothing
to gain: ``auto`` starts it only when the CPU reports a hypervisor.

The spinner exits when its parent does (PR_SET_PDEATHSIG, and a parent check every few
milliseconds), so a killed daemon leaves none behind.

Many labctl processes on one host (agents, ``spread``): each tick is pinned to the CPU with the
fewest labctl ticks already pinned (read from /proc), and a CPU that already has a labctl
spinner gets no second one. Without it every process pinned itself and its spinner to the same
(highest) CPU: 30 agents on one CPU of two (issue 14).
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


def start_if_wanted(mode: KeepAwakeMode | str, spread: bool = False) -> CpuKeepAwake | None:
    """Spinners started if ``mode`` asks for them on this machine, else None; ``spread``: the
    tick goes to the CPU with the fewest labctl ticks pinned, sharing a spinner already there."""
    if not wanted(KeepAwakeMode(mode)):
        return None
    if not spread:
        return CpuKeepAwake().start()
    cpu = choose_cpu(os.sched_getaffinity(0), pinned_ticks())
    return CpuKeepAwake([cpu], share=True).start()


def choose_cpu(allowed: set[int], pinned: dict[int, int]) -> int:
    """The allowed CPU with the fewest ticks pinned to it; ties go to the highest-numbered."""
    return min(sorted(allowed, reverse=True), key=lambda cpu: pinned.get(cpu, 0))


def _is_labctl(argv: list[str]) -> bool:
    return any(a == "labctl" or a.endswith("/labctl") for a in argv[:3]) or "labctl.__main__" in argv[:3]


def _argv(pid_dir: Path) -> list[str]:
    try:
        return pid_dir.joinpath("cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _single_cpu(pid_dir: Path) -> int | None:
    """The one CPU a process is pinned to, None when it may run on several (or is gone)."""
    try:
        text = pid_dir.joinpath("status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("Cpus_allowed_list:"):
            value = line.split(":", 1)[1].strip()
            return int(value) if value.isdigit() else None
    return None


def pinned_ticks(proc: Path = Path("/proc"), me: int | None = None) -> dict[int, int]:
    """How many other labctl processes (``labctl run``/``agent``) are pinned to each CPU."""
    me = os.getpid() if me is None else me
    counts: dict[int, int] = {}
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit() or int(pid_dir.name) == me:
            continue
        argv = _argv(pid_dir)
        if not _is_labctl(argv) or not ({"run", "agent"} & set(argv[:4])):
            continue
        cpu = _single_cpu(pid_dir)
        if cpu is not None:
            counts[cpu] = counts.get(cpu, 0) + 1
    return counts


def spinner_cpus(proc: Path = Path("/proc")) -> set[int]:
    """CPUs on which a labctl keep-awake spinner runs (any parent)."""
    cpus: set[int] = set()
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        argv = _argv(pid_dir)
        if "labctl.runtime.keepawake" in argv[:3]:
            i = argv.index("labctl.runtime.keepawake")
            if i + 1 < len(argv) and argv[i + 1].isdigit():
                cpus.add(int(argv[i + 1]))
    return cpus


class CpuKeepAwake:
    """A SCHED_IDLE spinner on one CPU, and the calling (tick) thread pinned there. A context manager.

    ``cpus``: where to spin (default: the highest-numbered CPU this thread may use). With
    ``pin_caller`` the calling thread — and threads and processes it starts afterwards — runs
    on the first of them until ``stop``. ``share``: no spinner on a CPU where a labctl spinner
    already runs (it keeps that CPU awake for every process pinned there while its owner lives).
    """

    def __init__(self, cpus: list[int] | None = None, pin_caller: bool = True, share: bool = False) -> None:
        self.cpus = [max(os.sched_getaffinity(0))] if cpus is None else list(cpus)
        self.pin_caller = pin_caller
        self.share = share
        self.procs: list[subprocess.Popen] = []
        self._caller_affinity: set[int] | None = None

    def start(self) -> CpuKeepAwake:
        parent = str(os.getpid())
        busy = spinner_cpus() if self.share else set()
        for cpu in (c for c in self.cpus if c not in busy):
            self.procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "labctl.runtime.keepawake", str(cpu), parent],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        if self.pin_caller:
            self._caller_affinity = os.sched_getaffinity(0)
            os.sched_setaffinity(0, {self.cpus[0]})
        return self

    def stop(self) -> None:
        """Terminate and reap every spinner; the calling thread may run anywhere again."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs:
            proc.wait()
        self.procs = []
        if self._caller_affinity is not None:
            os.sched_setaffinity(0, self._caller_affinity)
            self._caller_affinity = None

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
