"""Agents on separate hosts (issue 14, point 4): every host a Linux network namespace.

The supervisor (``labctl run``, the Zenoh router) is the hub namespace ``sup`` at 10.213.0.1,
the robot processes share the namespace ``robots`` (the robots' own network), and each agent
(``labctl agent``) runs on its own host namespace, joined to the hub by its own veth pair
(labctl.tools.netns; nothing outside the namespaces is touched). Faults between hosts: a link
cut (``ip link set … down`` on the hub's end of a host's veth) that heals, a host frozen
(SIGSTOP of its processes) and thawed, added delay and stalls ("loss" over TCP) and a cut
through the fault proxy (labctl.tools.faultproxy). Asserted: the robot whose controller is cut
off stops (its own watchdog) and its follower stops (``agents.leader_timeout_s``); after the
partition heals the formation resumes through the normal resume rule with no burst of stale
commands at the robot; the agents' own sessions record what they did while the supervisor
could not see them. Time bounds are wide (a busy machine); the figures are printed.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
import yaml

from labctl.agents.agent import LEADER_AGENT_LOST
from labctl.session.agents_merge import read_merged
from labctl.session.reader import read_session
from labctl.tools.netns import NetnsLab, unavailable_reason
from tests.conftest import stop_processes
from tests.test_e2e_agents import ENV, _profile, _sessions

_WHY = unavailable_reason()
pytestmark = pytest.mark.skipif(_WHY is not None, reason=f"network namespaces not available: {_WHY}")

PORT = 7460
PROXY_PORT = 7461
HOSTS = {"R3": "h3", "R2": "h2", "R1": "h1"}
"""The host of each robot's agent."""
WATCHDOG_S = 0.25
PREFLIGHT_S = 60.0
"""drivers.preflight_timeout_s: the agents' start (imports, bus, drivers) takes over 20 s when the
machine's load is ~40 (other test suites), and the supervisor waits this long for them."""
WINDOW_S = 0.005
DELAY_S = 0.005
"""Added one-way delay through the proxy [s]: a lab's Wi-Fi; well below stale_pose_s (50 ms: at
20 ms the proxy's own scheduling on a loaded machine already pushes poses past it)."""


class Lines:
    """A child's stderr lines as they come, each with its arrival [s, monotonic] (a reader thread;
    the session on disk lags by seconds: the recorder writes in chunks)."""

    def __init__(self, stream) -> None:
        self.lines: list[tuple[float, str]] = []
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append((time.monotonic(), line))

    def resumed(self, robot: str, after: float) -> bool:
        """Whether the agent printed ``robot``'s resume event after ``after`` [s, monotonic]."""
        return any(t > after and "[resume]" in line and f"{robot}: all clear" in line for t, line in list(self.lines))

    def text(self) -> str:
        return "".join(line for _, line in self.lines)


class Run:
    """The processes of one decentralised run across namespaces."""

    def __init__(self, lab: NetnsLab, tmp_path: Path, duration_s: float, proxied: str | None = None) -> None:
        self.lab, self.tmp = lab, tmp_path
        hub = lab.address("sup")
        path, data = _profile(tmp_path, PORT, duration_s, host=hub)
        data["insecure"] = True  # listeners on the namespaces' own 10.213.0.0/24, reachable from nowhere else
        # the partitions here must heal, not end the agents: a cut's `ip` calls took over 10 s in a
        # CI run (the kernel's rtnl lock), and an agent whose supervisor is silent longer ends its run
        data["agents"]["supervisor_timeout_s"] = 120.0
        for drivers in (data["drivers"], data["agents"]["drivers"]):
            drivers["preflight_timeout_s"] = PREFLIGHT_S
        path.write_text(yaml.safe_dump(data))
        self.path, self.data = path, data
        self.proxied_path = None
        if proxied is not None:
            self.proxied_path = tmp_path / "proxied.yaml"
            proxied_data = yaml.safe_load(path.read_text())
            proxied_data["agents"]["bus"]["connect"] = [f"tcp/{hub}:{PROXY_PORT}"]
            for key in ("pose_source", "default_link"):
                proxied_data["agents"]["drivers"][key]["connect"] = [f"tcp/{hub}:{PROXY_PORT}"]
            self.proxied_path.write_text(yaml.safe_dump(proxied_data))
        self.proxied = proxied
        self.procs: list = []
        self.agents: dict = {}
        self.stderr: dict[str, Lines] = {}
        self.proxy = None

    def start(self) -> None:
        lab, hub = self.lab, self.lab.address("sup")
        if self.proxied is not None:
            self.proxy = lab.popen("sup", [sys.executable, "-m", "labctl.tools.faultproxy", "--listen", f"{hub}:{PROXY_PORT}",
                                           "--connect", f"{hub}:{PORT}", "--realtime", "10"],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=ENV)
            assert "ready" in self.proxy.stdout.readline()
        self.supervisor = lab.popen(
            "sup", [sys.executable, "-m", "labctl", "run", str(self.path), "--out", str(self.tmp / "sup"), "--no-keyboard"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
        self.procs.append(self.supervisor)
        self.supervisor_err = Lines(self.supervisor.stderr)
        lab.wait_listening("robots", hub, PORT)
        for r in self.data["robots"]:
            pose = ",".join(str(v) for v in r["initial_pose"])
            self.procs.append(lab.popen("robots", [
                sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", r["name"], "--mode", "client",
                "--connect", f"tcp/{hub}:{PORT}", "--no-scouting", "--pose", pose,
                "--watchdog", str(WATCHDOG_S), "--stats-out", str(self.tmp / f"robot-{r['name']}.json"),
            ], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV))
        for robot, host in HOSTS.items():
            path = self.proxied_path if host == self.proxied else self.path
            self.agents[robot] = lab.popen(host, [
                sys.executable, "-m", "labctl", "agent", str(path), "--robot", robot,
                "--out", str(self.tmp / f"agent-{robot}"), "--duration", "60",
            ], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
            self.procs.append(self.agents[robot])
            self.stderr[robot] = Lines(self.agents[robot].stderr)

    def wait_resumed(self, robot: str, after: float, timeout_s: float) -> None:
        """Wait until ``robot``'s agent printed its resume event after ``after`` [s, monotonic]."""
        deadline = time.monotonic() + timeout_s
        while not self.stderr[robot].resumed(robot, after):
            if time.monotonic() > deadline:
                tails = {r: lines.text()[-800:] for r, lines in self.stderr.items()}
                tails["supervisor"] = self.supervisor_err.text()[-1500:]
                raise AssertionError(f"{robot} did not resume within {timeout_s} s; agents' stderr: {tails}")
            time.sleep(0.1)

    def proxy_command(self, line: str) -> dict:
        self.proxy.stdin.write(line + "\n")
        self.proxy.stdin.flush()
        return json.loads(self.proxy.stdout.readline())

    def finish(self, interrupt: bool = False) -> None:
        """Wait for the supervisor's end of the run (``interrupt``: end it now with Ctrl-C, as an
        operator would), then stop the robots (they write their stats)."""
        if interrupt:
            self.supervisor.send_signal(signal.SIGINT)
        self.supervisor.wait(timeout=60)
        self.supervisor_err.thread.join(timeout=10)
        self.err = self.supervisor_err.text()
        for robot, p in self.agents.items():
            p.wait(timeout=30)
            assert p.returncode == 0, f"agent {robot}: exit {p.returncode}: {self.stderr[robot].text()[-2000:]}"
        for p in self.procs:  # robots write their stats at exit: give them time on a busy machine
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
        stop_processes(self.procs + ([self.proxy] if self.proxy else []))

    def robot_commands(self, robot: str) -> list[list]:
        return json.loads((self.tmp / f"robot-{robot}.json").read_text())["received"]

    def session(self, robot: str):
        return read_session(_sessions(self.tmp / f"agent-{robot}")[0])


@pytest.fixture
def lab():
    with NetnsLab(["sup", "robots", *HOSTS.values()]) as made:
        yield made


def _burst(commands: list[list], after: float) -> tuple[float, int, int, int]:
    """After ``after`` [s, monotonic]: how long until the robot applied a command again [s], the
    most commands it applied in one 5 ms window of the 100 ms from then, how many of those took
    longer than the watchdog beyond the quickest command of the run to arrive (stale, the robot's
    rule), and how many were not stops.
    (The robot applies the newest at each 5 ms step; a burst is what a sender's buffers held.)"""
    later = [c for c in commands if c[0] >= after]
    if not later:
        return float("inf"), 0, 0, 0
    t0 = later[0][0]
    head = [c for c in later if c[0] < t0 + 0.1]
    per_window: dict[int, int] = {}
    for c in head:
        w = int((c[0] - t0) / WINDOW_S)
        per_window[w] = per_window.get(w, 0) + 1
    quickest = min(c[0] - c[1] for c in commands)
    stale = sum(1 for c in head if c[0] - c[1] - quickest > WATCHDOG_S)
    return t0 - after, max(per_window.values()), stale, sum(1 for c in head if not c[4])


def _cut_off_at(commands: list[list], fault: tuple[float, float], until: float) -> float:
    """When the fault took effect [s, monotonic]: the robot's last command before ``until``.
    ``fault``: before and after the call that made it (forking ``ip`` took up to 3 s at a load
    of 80); no command may arrive after that, and from the last one the robot's own watchdog
    stops it ``WATCHDOG_S`` later."""
    before = [c[0] for c in commands if c[0] < until]
    assert before and all(t < fault[1] + 0.02 for t in before), "the robot kept getting commands during the fault"
    assert max(before) > fault[0] - 0.05, "the robot was not being commanded when the fault began"
    return max(before)


def _timed(action) -> tuple[float, float]:
    """Monotonic time [s] before and after ``action()``."""
    t0 = time.monotonic()
    action()
    return t0, time.monotonic()


def _stop_latency(session, robot: str, fault_at: float, reasons: tuple[str, ...]) -> float:
    """From ``fault_at`` to the first tick of ``session`` that stopped ``robot`` for one of ``reasons`` [s]."""
    lost = [t for t in session.ticks if t["now"] >= fault_at and (t.get("extra_stops") or {}).get(robot) in reasons]
    assert lost, f"{robot} never stopped for {reasons}"
    return lost[0]["now"] - fault_at


def _stops_between(session, robot: str, t0: float, t1: float) -> Counter:
    """The reasons of ``robot``'s stop events in its agent's session between ``t0`` and ``t1`` [s, monotonic]."""
    return Counter(e["reason"] for e in session.events
                   if e["kind"] == "stop" and e["robot"] == robot and t0 <= e["time_s"] < t1)


def _resumed(session, robot: str, after: float):
    """The first tick after ``after`` that moved ``robot`` again, and the resume event before it."""
    moving = [t for t in session.ticks if t["now"] > after and t["applied"][robot] != [0.0, 0.0]]
    assert moving, f"{robot} never moved again after the fault"
    resumes = [e for e in session.events if e["kind"] == "resume" and e["robot"] == robot and e["tick"] <= moving[0]["tick"]]
    assert resumes, f"{robot} moved again without the resume rule"
    return moving[0]


def test_a_cut_link_and_a_frozen_host_stop_their_robots_and_the_formation_resumes_when_they_heal(lab, tmp_path):
    """The run is long (90 s) and ended by Ctrl-C once the formation is back after the thaw:
    after a heal, TCP's retransmission back-off (longer when a slow ``ip`` call lengthened the
    cut) decides when R2's link returns, which no fixed run length covers on a busy machine."""
    run = Run(lab, tmp_path, duration_s=90.0)
    try:
        run.start()
        run.wait_resumed("R1", 0.0, 2 * PREFLIGHT_S)
        time.sleep(1.5)
        cut = _timed(lambda: lab.link("h2", up=False))  # R2's agent cut off: R2 (its controller) and R1 (its leader) stop
        time.sleep(1.5)
        healed_at = time.monotonic()
        lab.link("h2", up=True)
        run.wait_resumed("R1", healed_at, 30)
        time.sleep(0.5)
        frozen = _timed(lambda: lab.freeze("h1", True))  # R1's agent frozen: R1's robot stops on its own watchdog
        time.sleep(1.0)
        thawed_at = time.monotonic()
        lab.freeze("h1", False)
        run.wait_resumed("R1", thawed_at, 30)
        run.finish(interrupt=True)
    finally:
        stop_processes(run.procs)
    assert run.supervisor.returncode == 130, run.err[-3000:]
    r1, r2 = run.session("R1"), run.session("R2")
    timeout = run.data["agents"]["leader_timeout_s"]
    # cut: the follower stops within the leader timeout, the cut-off robot on its watchdog
    cut_at = _cut_off_at(run.robot_commands("R2"), cut, healed_at)
    follower = _stop_latency(r1, "R1", cut_at, (LEADER_AGENT_LOST,))
    # heal: the robot gets commands again, none stale and no burst; both resume through the rule
    gap, burst, stale, moving = _burst(run.robot_commands("R2"), healed_at)
    r2_back = _resumed(r2, "R2", healed_at)["now"] - healed_at
    r1_back = _resumed(r1, "R1", healed_at)["now"] - healed_at
    print(f"cut ({(cut[1] - cut[0]) * 1e3:.0f} ms for ip): R1 stopped {follower * 1e3:.0f} ms after R2's last command "
          f"(leader timeout {timeout * 1e3:.0f} ms), R2's robot {WATCHDOG_S * 1e3:.0f} ms after it (watchdog); healed: R2's robot commanded again after "
          f"{gap * 1e3:.0f} ms, max {burst} per 5 ms, {stale} stale, {moving} not stops; R2 moved {r2_back:.2f} s, R1 {r1_back:.2f} s after")
    assert follower < timeout + 1.0
    assert stale == 0 and moving == 0  # nothing stale applied; motion only after the resume rule (resume_hold_s)
    # freeze: R1's robot stops on its watchdog; after the thaw no stale command and no burst
    frozen_at = _cut_off_at(run.robot_commands("R1"), frozen, thawed_at)
    gap, burst, stale, moving = _burst(run.robot_commands("R1"), thawed_at)
    r1_thaw = _resumed(r1, "R1", thawed_at)["now"] - thawed_at
    print(f"freeze ({(frozen[1] - frozen[0]) * 1e3:.0f} ms to list and stop the pids, last command "
          f"{(frozen_at - frozen[0]) * 1e3:.0f} ms after the start): R1's robot stopped {WATCHDOG_S * 1e3:.0f} ms later; thawed: commanded again after {gap * 1e3:.0f} ms, "
          f"max {burst} per 5 ms, {stale} stale, {moving} not stops; R1 moved {r1_thaw:.2f} s after")
    assert stale == 0 and moving == 0  # nothing stale applied; motion only after the resume rule (resume_hold_s)
    rejected = json.loads((tmp_path / "robot-R2.json").read_text())["rejected"]
    print(f"R2's robot rejected {rejected}")
    _merged_shows_the_cut(run, "R2", cut_at, healed_at)


def _merged_shows_the_cut(run: Run, robot: str, cut_at: float, healed_at: float) -> None:
    """``labctl merge``: the supervisor recorded the agent's last report through the cut; merged
    with the agents' sessions it shows what the agent did (its robot stopped, and why)."""
    sup = _sessions(run.tmp / "sup")[0]
    agents = [_sessions(run.tmp / f"agent-{r}")[0] for r in HOSTS]
    done = subprocess.run([sys.executable, "-m", "labctl", "merge", str(sup), *map(str, agents), "--json"],
                          capture_output=True, text=True, timeout=120, env=ENV, check=False)
    assert done.returncode == 0, done.stderr
    spans = [s for s in json.loads(done.stdout)["blind_spans"] if s["robot"] == robot]
    own = {t["tick"]: t for t in run.session(robot).ticks}
    cut_tick = next(k for k, t in sorted(own.items()) if t["now"] >= cut_at)
    heal_tick = next(k for k, t in sorted(own.items()) if t["now"] >= healed_at)
    during = [s for s in spans if s["first_tick"] < heal_tick and s["last_tick"] > cut_tick]
    assert during, f"no blind span of {robot} during the cut (ticks {cut_tick}-{heal_tick}): {spans}"
    covered = sum(min(s["last_tick"], heal_tick) - max(s["first_tick"], cut_tick) + 1 for s in during)
    moved = sum(s["agent_moving_ticks"] for s in during)
    print(f"merge: supervisor blind to {robot} for {covered} of the cut's {heal_tick - cut_tick} ticks; "
          f"its agent moved it {moved} of them; {[s['agent_events'] for s in during]}")
    assert covered > (heal_tick - cut_tick) // 2
    assert any("stop" in k for s in during for k in s["agent_events"]) or any(s["agent_stops"] for s in during)
    raw, merged = read_session(sup), read_merged(sup)
    k = during[0]["last_tick"]
    seen, fixed = (next(t for t in s.ticks if t["tick"] == k)["applied"].get(robot) for s in (raw, merged))
    assert fixed == own[k]["applied"][robot] and seen != fixed


def test_delay_loss_and_a_healing_partition_through_the_fault_proxy(lab, tmp_path):
    """The leader's agent (R3, host h3) reaches the supervisor's router only through the proxy."""
    run = Run(lab, tmp_path, duration_s=14.0, proxied="h3")
    try:
        run.start()
        run.proxy_command(f"delay {DELAY_S}")
        run.wait_resumed("R2", 0.0, 2 * PREFLIGHT_S)
        time.sleep(1.0)
        lossy_at = time.monotonic()
        run.proxy_command("loss 0.01 0.2")  # a lost segment stalls R3's stream 0.2 s (TCP's minimum RTO)
        time.sleep(1.5)
        stalls = run.proxy_command("loss 0")["stalls"]
        time.sleep(1.0)
        cut = _timed(lambda: run.proxy_command("cut"))
        time.sleep(1.5)
        healed_at = time.monotonic()
        held = run.proxy_command("heal")["held_bytes"]
        run.wait_resumed("R2", healed_at, 30)
        run.finish()
    finally:
        stop_processes(run.procs)
    assert run.supervisor.returncode == 0, run.err[-3000:]
    r2, r3 = run.session("R2"), run.session("R3")
    timeout = run.data["agents"]["leader_timeout_s"]
    # delay alone: the formation moves; the stalls (longer than stale_pose_s and the leader timeout) stop it
    delayed = [t for t in r2.ticks if t["now"] < lossy_at and t["applied"]["R2"] != [0.0, 0.0]]
    lossy = {robot: _stops_between(s, robot, lossy_at, cut[0]) for robot, s in (("R3", r3), ("R2", r2))}
    # the partition: R3's robot stops on its watchdog, R2 within the leader timeout
    cut_at = _cut_off_at(run.robot_commands("R3"), cut, healed_at)
    follower = _stop_latency(r2, "R2", cut_at, (LEADER_AGENT_LOST,))
    gap, burst, stale, moving = _burst(run.robot_commands("R3"), healed_at)
    r3_back = _resumed(r3, "R3", healed_at)["now"] - healed_at
    r2_back = _resumed(r2, "R2", healed_at)["now"] - healed_at
    print(f"delay {DELAY_S * 1e3:.0f} ms: R2 moved {len(delayed)} ticks; loss: {stalls} stalls of 0.2 s in 1.5 s, "
          f"stops {lossy}; cut: R2 stopped "
          f"{follower * 1e3:.0f} ms after R3's last command; healed ({held} bytes held): R3's robot "
          f"commanded again after {gap * 1e3:.0f} ms, max {burst} per 5 ms, {stale} stale, {moving} not stops; R3 moved {r3_back:.2f} s, "
          f"R2 {r2_back:.2f} s after")
    assert delayed and stalls > 0 and any(lossy.values())
    assert follower < timeout + 1.0
    assert stale == 0 and moving == 0  # nothing stale applied; motion only after the resume rule (resume_hold_s)
