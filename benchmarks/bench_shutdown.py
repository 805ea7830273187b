"""How fast ``labctl run`` honours SIGINT/SIGTERM, per phase: the time from the signal to every
robot's stop command (``stop_latency_s``), to the end of the run (``shutdown_s``; both as
recorded in the session) and to the process's exit (measured here).

Phases: ``preflight`` (a body is never tracked, so pre-flight would wait 30 s) and ``run``
(ticking, simulated lab). Each round starts a real ``labctl run`` child process.

    .venv/bin/python benchmarks/bench_shutdown.py --rounds 5
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parent.parent


def _profile(folder: Path, phase: str) -> Path:
    data = yaml.safe_load((REPO / "profiles" / "paper-exp1-adrc.yaml").read_text())
    if phase == "preflight":
        poses = {r["name"]: r["initial_pose"] for r in data["robots"] if r["name"] != "R1"}
        data["drivers"] = {"pose_source": {"driver": "mock", "poses": poses}, "default_link": {"driver": "mock"},
                           "preflight_timeout_s": 30.0}
    path = folder / f"{phase}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def one_round(phase: str, sig: int, wait_s: float) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="labctl-bench-shutdown-") as tmp:
        folder = Path(tmp)
        out = folder / "out"
        proc = subprocess.Popen(
            [sys.executable, "-m", "labctl", "run", str(_profile(folder, phase)), "--out", str(out), "--no-keyboard",
             "--duration", "60", "--keep-cpu-awake", "off"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "RERUN": "off"},
        )
        try:
            deadline = time.monotonic() + 60
            while not out.exists() and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(wait_s)
            sent = time.monotonic()
            proc.send_signal(sig)
            proc.wait(30)
            exit_s = time.monotonic() - sent
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        (session,) = [p for p in out.iterdir() if p.is_dir()]
        meta = json.loads((session / "session.json").read_text())
        return {"stop_latency_s": meta["stop_latency_s"], "shutdown_s": meta["shutdown_s"], "exit_s": exit_s,
                "exit_code": proc.returncode}


def _p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(0.99 * (len(ordered) - 1))))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    print(f"{'phase':10} {'signal':8} {'what':15} {'median [ms]':>12} {'p99 [ms]':>10} {'max [ms]':>10}")
    for phase, wait_s in (("preflight", 1.0), ("run", 2.0)):
        for sig in (signal.SIGINT, signal.SIGTERM):
            rounds = [one_round(phase, sig, wait_s) for _ in range(args.rounds)]
            codes = {r["exit_code"] for r in rounds}
            for what in ("stop_latency_s", "shutdown_s", "exit_s"):
                values = [r[what] * 1e3 for r in rounds]
                print(f"{phase:10} {sig.name:8} {what:15} {statistics.median(values):12.1f} {_p99(values):10.1f} "
                      f"{max(values):10.1f}" + (f"   exit codes {sorted(codes)}" if what == "exit_s" else ""))


if __name__ == "__main__":
    main()
