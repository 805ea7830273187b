"""How far a live Rerun web viewer falls behind a real-time run, read from the viewer itself.

    .venv/bin/python benchmarks/bench_viewer_lag.py                          # this tree
    .venv/bin/python benchmarks/bench_viewer_lag.py --before HEAD~3          # + a git worktree of HEAD~3
    .venv/bin/python benchmarks/bench_viewer_lag.py --screenshot docs/images/live-dashboard.png

Per tree: ``labctl run paper-exp1-adrc --rerun serve:127.0.0.1:PORT`` in real time (the run's
own gRPC server), ``rerun --serve-web`` hosting the web viewer (it ships with rerun-sdk)
pointed at that server, and Debian's ``chromium`` headless (software WebGL) opening it, driven
over the DevTools protocol (:mod:`viewer_cdp`, a hand-written websocket client). At 10, 30 and
60 s after the page opens, the benchmark reads the viewer's state
(``WebHandle.viewer_state()``: the Viewer Control API's GetStateResponse, protobuf) and takes
the time cursor on ``control_time`` and the latest control time the viewer holds; after the
run, the session log's ticks (their daemon-clock ``now`` is CLOCK_MONOTONIC, the clock the
probes read) give the run's own control time at each probe. Lag = run − viewer [s].

Printed: per probe, run time, viewer cursor, viewer's latest data, lag (the run's time is
taken at the middle of reading the state, ± half the read), frames the page drew per second
over the next 2 s (requestAnimationFrame; a software-rendered page draws few), the machine's
load average; the chunk rate of the live stream is bench_rerun_chunks.py's.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Iterator, Optional
from urllib.parse import quote

sys.path.insert(0, str(Path(__file__).resolve().parent))
from viewer_cdp import CdpError, Chromium
from worktrees import ROOT, compared_trees, tree_env
PROBES_S = (10.0, 30.0, 60.0)
FPS_JS = """new Promise(done => { let n = 0; const t0 = performance.now();
  const step = () => { n++; const dt = performance.now() - t0;
    if (dt < 2000) requestAnimationFrame(step); else done(1000 * n / dt); };
  requestAnimationFrame(step); })"""
"""Frames the page draws per second over 2 s (requestAnimationFrame callbacks)."""


# -- the viewer's state: a tiny protobuf reader -----------------------------------------------
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if not b & 0x80:
            return value, i
        shift += 7


def pb_fields(buf: bytes) -> list[tuple[int, object]]:
    """Top-level (field number, value) of a protobuf message: ints for varints, bytes for
    length-delimited fields; raises ValueError when ``buf`` is not a message."""
    out: list[tuple[int, object]] = []
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        field, wire = key >> 3, key & 7
        if field == 0:
            raise ValueError("field 0")
        if wire == 0:
            v, i = _varint(buf, i)
            out.append((field, v))
        elif wire == 2:
            n, i = _varint(buf, i)
            if i + n > len(buf):
                raise ValueError("truncated")
            out.append((field, buf[i : i + n]))
            i += n
        elif wire == 1:
            out.append((field, int.from_bytes(buf[i : i + 8], "little")))
            i += 8
        elif wire == 5:
            out.append((field, int.from_bytes(buf[i : i + 4], "little")))
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
    return out


def _messages(buf: bytes, depth: int = 0) -> Iterator[list[tuple[int, object]]]:
    """Every nested message of ``buf`` that parses (strings that happen to parse are harmless)."""
    try:
        fields = pb_fields(buf)
    except (ValueError, IndexError):
        return
    yield fields
    if depth < 8:
        for _, v in fields:
            if isinstance(v, bytes) and v:
                yield from _messages(v, depth + 1)


def _names_timeline(value: object, timeline: str) -> bool:
    if not isinstance(value, bytes):
        return False
    try:
        return (1, timeline.encode()) in pb_fields(value)
    except (ValueError, IndexError):
        return False


def viewer_times(state: bytes, timeline: str = "control_time") -> dict[str, Optional[float]]:
    """From a GetStateResponse: ``cursor`` (the time cursor) and ``latest`` (the end of the data
    the viewer holds) on ``timeline`` [s; durations in ns on the wire]; None when absent.

    Shapes (field numbers, as read from rerun 0.41): a timeline entry ``{1: {1: name, 2: kind},
    3: {1: min, 2: max}, 4: …}``, the cursor ``{1: {1: name, 2: kind}, 3: {1: time}}``."""
    cursor = latest = None
    for fields in _messages(state):
        if not fields or not _names_timeline(fields[0][1], timeline) or fields[0][0] != 1:
            continue
        rest = dict(fields[1:])
        inner = rest.get(3)
        sub = dict(pb_fields(inner)) if isinstance(inner, bytes) else {}
        if 4 in rest:
            latest = sub.get(2, 0) / 1e9
        elif 3 in rest:
            cursor = sub.get(1, 0) / 1e9
    return {"cursor": cursor, "latest": latest}


# -- one measured run ---------------------------------------------------------------------------
def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    import socket

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"process exited with code {proc.returncode} before listening on {port}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on port {port} after {timeout_s:g} s")


def _loadavg() -> float:
    """The machine's 1-minute load average (the viewer shares the CPU with everything else)."""
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return float("nan")


def _run_time_at(session_dir: Path, probes_mono: list[float]) -> list[Optional[float]]:
    """The run's control time k·h at each probe (monotonic s): the last tick begun by then."""
    from labctl.session.reader import read_session

    s = read_session(session_dir)
    nows = [(rec["now"], rec["t"]) for rec in s.ticks]
    out: list[Optional[float]] = []
    for p in probes_mono:
        before = [t for now, t in nows if now <= p]
        out.append(before[-1] if before else None)
    return out


def measure(tree: Path, label: str, args: argparse.Namespace, work: Path,
            screenshot: Optional[Path] = None) -> dict:
    """One run from source tree ``tree`` with a headless web viewer; probes and lags."""
    env = tree_env(tree, RERUN_ANALYTICS="0", CI="1")
    grpc, web = _free_port(), _free_port()
    out = work / f"sessions-{label}"
    duration = max(args.probes) + args.lead + 8.0
    run_log = open(work / f"run-{label}.log", "w")
    run = subprocess.Popen([sys.executable, "-m", "labctl", "run", args.profile, "--duration", f"{duration:g}",
                            "--out", str(out), "--no-keyboard", "--rerun", f"serve:127.0.0.1:{grpc}"],
                           cwd=tree, env=env, stdin=subprocess.DEVNULL, stdout=run_log, stderr=subprocess.STDOUT)
    procs: list[subprocess.Popen] = [run]
    browser: Optional[Chromium] = None
    probes: list[dict] = []
    try:
        _wait_listening(grpc, run, 60.0)
        url = f"rerun+http://127.0.0.1:{grpc}/proxy"
        rerun_bin = Path(__import__("rerun_cli").__file__).with_name("rerun")  # not the wrapper script,
        host = subprocess.Popen([str(rerun_bin), "--serve-web",  # whose child would outlive a terminate
                                 "--bind", "127.0.0.1", "--web-viewer-port", str(web), url],
                                env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(host)
        _wait_listening(web, host, 30.0)
        time.sleep(max(0.0, args.lead - 1.0))
        opened = time.monotonic()
        browser = Chromium(f"http://127.0.0.1:{web}/?url={quote(url, safe='')}", work / f"chromium-{label}",
                           width=args.width, height=args.height)
        for at in args.probes:
            time.sleep(max(0.0, opened + at - time.monotonic()))
            t0 = time.monotonic()
            try:
                raw = browser.evaluate("window._handle ? Array.from(window._handle.viewer_state()) : null")
                t1 = time.monotonic()
                times = viewer_times(bytes(raw)) if raw else {"cursor": None, "latest": None}
                times["read_s"] = t1 - t0  # the state is taken somewhere in here: lag ± read_s / 2
                times["fps"] = browser.evaluate(FPS_JS)
            except CdpError as exc:
                times = {"cursor": None, "latest": None, "error": str(exc)}
            mono = (t0 + times["read_s"] / 2) if "read_s" in times else t0
            probes.append({"after_open_s": at, "mono": mono, "load": _loadavg(), **times})
            if screenshot is not None and at == args.screenshot_at:
                try:
                    browser.screenshot(screenshot)
                except CdpError as exc:  # a page too busy to answer: the figures still count
                    print(f"screenshot not taken: {exc}", file=sys.stderr)
        run.wait(duration + 60)
    finally:
        if browser is not None:
            browser.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        run_log.close()
    if run.returncode not in (0, None):
        tail = (work / f"run-{label}.log").read_text()[-2000:]
        raise RuntimeError(f"labctl run ({label}) exited with code {run.returncode}:\n{tail}")
    session = next(out.iterdir())
    for probe, run_t in zip(probes, _run_time_at(session, [p["mono"] for p in probes])):
        probe["run_s"] = run_t
        probe["lag_s"] = None if run_t is None or probe["cursor"] is None else run_t - probe["cursor"]
        probe["ingest_lag_s"] = None if run_t is None or probe["latest"] is None else run_t - probe["latest"]
        del probe["mono"]
    return {"label": label, "tree": str(tree), "probes": probes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--profile", default="paper-exp1-adrc")
    parser.add_argument("--before", help="git revision to measure too (a temporary git worktree)")
    parser.add_argument("--probes", type=lambda t: [float(v) for v in t.split(",")], default=list(PROBES_S),
                        help="s after opening the viewer, comma-separated")
    parser.add_argument("--lead", type=float, default=3.0, help="s between the run's start and opening the viewer")
    parser.add_argument("--width", type=int, default=1600)
    parser.add_argument("--height", type=int, default=1000)
    parser.add_argument("--screenshot", type=Path, help="PNG of the dashboard of this tree's run")
    parser.add_argument("--screenshot-at", type=float, default=30.0, help="at this probe [s after opening]")
    parser.add_argument("--json", type=Path, help="write the results here too")
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory(prefix="bench-viewer-lag-") as tmp, \
            compared_trees(args.before, names=("before ({})", "", "after (this tree)")) as trees:
        for label, tree in trees.items():
            shot = args.screenshot if tree == ROOT else None
            results.append(measure(tree, label.split()[0], args, Path(tmp), shot))
    print(f"{'tree':<8} {'after open [s]':>14} {'run [s]':>8} {'viewer [s]':>10} {'latest [s]':>10} {'lag [s]':>8}"
          f" {'± [s]':>6} {'fps':>5} {'load':>5}")
    for r in results:
        for p in r["probes"]:
            f = lambda v: "—" if v is None else f"{v:.2f}"
            print(f"{r['label']:<8} {p['after_open_s']:>14g} {f(p['run_s']):>8} {f(p['cursor']):>10} "
                  f"{f(p['latest']):>10} {f(p['lag_s']):>8} {f(p.get('read_s') and p['read_s'] / 2):>6} {f(p.get('fps')):>5} {f(p.get('load')):>5}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
