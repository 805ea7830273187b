"""A robot never moves on old commands of a sender it has not confirmed (drivers/zenoh_bus/robot.py:
StaleCommands' baseline formation, SenderOrder's candidate, cmd.clock; KEYS.md "cmd.clock").

The attacks run against a real robot process on a loopback Zenoh router: a fresh robot given
commands sent 5 s ago, paced as they were sent (stamped on this host's clock, as every labctl
link stamps them), and a burst of old commands from another clock delivered at once (a
partition that heals after the robot restarted), followed by the sender's fresh commands."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from labctl.drivers.zenoh_bus import codec
from labctl.drivers.zenoh_bus.robot import (
    FORM_S,
    OLD_SENDER,
    STALE,
    UNCONFIRMED,
    EmulatedRobot,
    StaleCommands,
    parse_args,
)
from tests.conftest import free_port, stop_processes


def test_a_burst_never_forms_a_baseline_and_fresh_commands_after_it_do():
    rule = StaleCommands(max_age_s=0.25)
    offset = 1000.0  # another host's clock: only differences count
    burst = [rule.stale(50.0 + i * 1e-5, 40.0 + 0.005 * i - offset, i + 1) for i in range(400)]  # 2 s of commands at once
    assert burst == [UNCONFIRMED] * 400 and not rule.formed
    verdicts = [rule.stale(50.01 + 0.005 * i, 50.0 + 0.005 * i - offset, 401 + i) for i in range(100)]
    first = verdicts.index(None)
    assert set(verdicts[:first]) == {UNCONFIRMED} and set(verdicts[first:]) == {None}
    assert 0.005 * first <= FORM_S + 0.01  # a healthy sender is held FORM_S, not more
    assert rule.stale(51.0, 45.0 - offset, 600) == STALE  # the burst, resent later: stale against the formed baseline
    # a stop is never held (it only feeds the baseline)
    assert StaleCommands(0.25).stale(1.0, 0.5, 1, stop=True) is None


def test_a_command_on_the_robots_own_clock_is_judged_by_its_age_at_once():
    rule = StaleCommands(max_age_s=0.25)
    assert rule.stale(100.0, 95.0, 1, True, same_clock=True) == STALE  # 5 s old on our own clock: never applied
    assert rule.stale(100.0, 99.999, 2, True, same_clock=True) is None  # fresh: applied at once, no hold
    assert rule.formed


class _Cmd:
    def __init__(self, payload: bytes) -> None:
        import zenoh

        self.kind = zenoh.SampleKind.PUT
        self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()


def test_a_new_senders_old_burst_neither_moves_the_robot_nor_takes_it_over(monkeypatch):
    """Sender A drives; B (never heard: a restarted agent's buffered commands) arrives as a burst
    of 2-s-old commands. Before, B took over at its first command (A then refused as
    old_sender) and its burst was the new baseline, so it drove the robot."""
    clock = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: clock[0])
    robot = EmulatedRobot("R1", parse_args(["--robot", "R1", "--connect", "tcp/127.0.0.1:1", "--pose", "0,0,0"]))

    def put(epoch, seq, sent, arrival, v=0.2):
        clock[0] = arrival
        before = robot.rx
        robot._on_cmd(_Cmd(codec.encode_command(seq, seq, sent, v, 0.0, 0.0, 0.0, False, epoch)))
        return robot.rx > before

    a, b = 11, 22
    applied_a = [put(a, seq, 100.0 + 0.005 * seq, 100.001 + 0.005 * seq) for seq in range(1, 60)]
    assert applied_a[-30:] == [True] * 30 and robot.order.epoch == a
    t = 100.3
    burst = [put(b, seq, t - 2.0 + 0.005 * seq - 700.0, t + 1e-5 * seq, v=0.5) for seq in range(1, 200)]
    assert not any(burst) and robot.order.epoch == a and robot.rejected[UNCONFIRMED] >= 199
    assert put(a, 60, t + 0.01, t + 0.011)  # A still the robot's sender
    assert robot.rejected.get(OLD_SENDER, 0) == 0


def _robot(port: int, tmp_path):
    stats = tmp_path / "robot.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "labctl.drivers.zenoh_bus.robot", "--robot", "R1", "--mode", "client",
         "--connect", f"tcp/127.0.0.1:{port}", "--no-scouting", "--pose", "0,0,0", "--stats-out", str(stats)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    return proc, stats


@pytest.mark.parametrize("case", ["paced, 5 s old, this host's clock", "burst of old commands, then fresh ones"])
def test_a_fresh_robot_process_never_moves_on_old_commands(tmp_path, case):
    from labctl.drivers.zenoh_bus.session import open_session

    port = free_port()
    router = open_session("router", [f"tcp/127.0.0.1:{port}"], [], False, False)
    statuses: list[dict] = []
    sub = router.declare_subscriber("labctl/lab/robot/R1/status", lambda s: statuses.append(json.loads(bytes(s.payload))))
    proc, stats = _robot(port, tmp_path)
    seq, epoch = 0, 987654321

    def put(t: float, clock: str = "") -> None:
        nonlocal seq
        seq += 1
        router.put("labctl/lab/robot/R1/cmd", codec.encode_command(seq, seq, t, 0.2, 0.0, 4.4, 4.4, False, epoch, clock))

    try:
        deadline = time.monotonic() + 20
        while not statuses and time.monotonic() < deadline:
            time.sleep(0.05)
        assert statuses, "robot never came up"
        if case.startswith("paced"):
            for _ in range(200):  # what a labctl link on this host puts (cmd.clock), held 5 s and replayed at its pace
                put(time.monotonic() - 5.0, codec.CLOCK_DOMAIN)
                time.sleep(0.005)
        else:
            t_old = time.monotonic() - 5.0 - 700.0  # another host's clock, 5 s ago
            for i in range(400):
                put(t_old + 0.005 * i)
            time.sleep(0.3)
            fresh_from = time.monotonic()
            for _ in range(100):
                put(time.monotonic() - 700.0)
                time.sleep(0.005)
        time.sleep(0.1)
    finally:
        stop_processes([proc])
        sub.undeclare()
        router.close()
    summary = json.loads(stats.read_text())
    moving = [c for c in summary["received"] if not c[4]]
    if case.startswith("paced"):
        assert moving == [] and summary["rejected"].get(STALE, 0) >= 150, summary["rejected"]
    else:
        assert all(c[0] >= fresh_from for c in moving) and summary["rejected"].get(UNCONFIRMED, 0) >= 300
        assert moving and moving[0][0] - fresh_from < 10 * FORM_S  # the fresh sender drives soon after
