"""Bluetooth link faults through the real path: socat ptys, emulator child processes, signals.

* A far end that stops reading (the emulator SIGSTOPped; or deaf but still sending STATUS, as
  an rfcomm link without credits) never stalls the event loop; the link goes down within a
  bound, drops and counts its backlog, closes within 2 s, and comes back only through a new
  session (reconnect, STOP, RESUME on a fresh challenge).
* Frames captured on the wire and replayed later (alone, as RESUME+COMMAND pairs, after a
  RESUME, after a reconnect) never move the robot: the emulator applies zero of them and
  counts them by cause; the host counts the session trouble they cause.
* ``labctl run`` with three robots on Bluetooth ptys, one emulator SIGSTOPped mid-run: the
  others keep getting commands, SIGTERM exits 143 within 2 s, the session is finalised.

Loop stalls are measured by a probe task that sleeps 1 ms: a stall caused by the link burns the
loop's CPU (a spin) or blocks it in a system call; the probe's CPU-time gap catches the first
on a busy machine, its wall-time gap (with a 10x margin) the second.
"""

from __future__ import annotations

import asyncio
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.codec import FrameType
from labctl.drivers.bluetooth.link import STOP_HEADROOM, BluetoothLink, BluetoothLinkOptions
from tests.conftest import PROFILES, stop_processes
from tests.test_bluetooth_link import SOCAT, EmulatorProcess, PtyPair, await_for, command, health_if, wait_for
from tests.test_bluetooth_link import emulators, pair  # noqa: F401 - shared fixtures

pytestmark = pytest.mark.skipif(SOCAT is None, reason="socat is not installed (Debian package socat)")

STALL_S = 0.020  # the bound on a loop stall
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}


class LoopProbe:
    """Sleeps 1 ms in a loop; keeps the largest wall and thread-CPU gaps between wake-ups [s]."""

    def __init__(self) -> None:
        self.max_wall = self.max_cpu = 0.0
        self.wakeups = 0
        self.over = 0  # wall gaps over STALL_S
        self._task: asyncio.Task | None = None

    def start(self) -> "LoopProbe":
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self

    def reset(self) -> None:
        self.max_wall = self.max_cpu = 0.0
        self.wakeups = self.over = 0

    async def _run(self) -> None:
        wall, cpu = time.monotonic(), time.thread_time()
        while True:
            await asyncio.sleep(0.001)
            w, c = time.monotonic(), time.thread_time()
            gap = w - wall - 0.001
            self.max_wall = max(self.max_wall, gap)
            self.max_cpu = max(self.max_cpu, c - cpu)
            self.over += gap > STALL_S
            self.wakeups += 1
            wall, cpu = w, c

    async def stop(self) -> None:
        self._task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await self._task

    def assert_no_stall(self) -> None:
        print(f"loop probe: {self.wakeups} wake-ups, max wall gap {self.max_wall * 1e3:.1f} ms, "
              f"max CPU gap {self.max_cpu * 1e3:.1f} ms, {self.over} wall gaps over {STALL_S * 1e3:.0f} ms")
        assert self.wakeups > 100
        assert self.max_cpu < STALL_S  # nothing in the loop ran 20 ms at a stretch
        assert self.max_wall < 10 * STALL_S  # nor blocked it (10x margin for a busy machine)
        assert self.over <= max(3, self.wakeups // 100)




def _receipts(path: Path) -> list[tuple[int, int, int]]:
    return [tuple(map(int, line.split())) for line in path.read_text().splitlines() if line.strip()]


def _assert_all_fresh(receipts: list[tuple[int, int, int]]) -> None:
    """Every applied COMMAND reached the robot within the watchdog of being sent (same clock),
    and none was applied twice."""
    assert receipts
    ages = [((rx - sent) & 0xFFFFFFFF) * 1e-6 for _, sent, rx in receipts]
    assert max(ages) <= codec.WATCHDOG_S, max(ages)
    keys = [(seq, sent) for seq, sent, _ in receipts]
    assert len(set(keys)) == len(keys)


async def _drive_until(link: BluetoothLink, probe: LoopProbe, predicate, timeout: float, period: float, what: str):
    """Send a command every ``period`` until ``predicate()``; track the transport's buffer."""
    deadline = time.monotonic() + timeout
    k, worst = 0, 0
    while not predicate():
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        link.send(command(k, 0.2, 0.0))
        transport = link._transport
        if transport is not None:
            worst = max(worst, transport.get_write_buffer_size())
        k += 1
        await asyncio.sleep(period)
    return worst


# -- a far end that stops reading --------------------------------------------------------


def test_sigstopped_robot_never_stalls_the_loop_and_the_link_drops_its_backlog(pair, emulators, tmp_path):
    receipts = tmp_path / "receipts.txt"
    emu = emulators(pair.robot, 1, "--receipt-log", str(receipts))
    options = BluetoothLinkOptions(port=str(pair.host), robot_id=1, reconnect_min_s=0.05, reconnect_max_s=0.5)

    async def scenario():
        link = BluetoothLink("R1", options)
        await link.open()
        probe = LoopProbe().start()
        try:
            await await_for(lambda: link.health().up, 10, "the link to come up")
            await _drive_until(link, probe, lambda: link.sent > 200, 10, 0.005, "commands out")
            probe.reset()
            emu.proc.send_signal(signal.SIGSTOP)
            stopped_at = time.monotonic()
            # 1 kHz of commands so the ~36 KB of pty and socat buffers fill in about a second
            await _drive_until(link, probe, lambda: not link.health().up, 10, 0.001, "the link to go down")
            down_after = time.monotonic() - stopped_at
            worst = await _drive_until(
                link, probe, lambda: link.fault_counts()["write_stall"] >= 1, 30, 0.001, "a write-backlog trip"
            )
            worst = max(worst, await _drive_until(
                link, probe, lambda: link.fault_counts()["reconnects"] >= 1, 10, 0.001, "the reconnect"
            ))
            quiet_until = time.monotonic() + 1.0  # the new session, unanswered: still down, still bounded
            worst = max(worst, await _drive_until(link, probe, lambda: time.monotonic() > quiet_until, 5, 0.001, "1 s"))
            probe.assert_no_stall()
            stalled = dict(link.fault_counts())
            down = link.health()
            t0 = time.monotonic()
            await link.close()
            closed_in = time.monotonic() - t0
        finally:
            await probe.stop()
        return down_after, worst, stalled, down, closed_in

    down_after, worst, counts, down, closed_in = asyncio.run(scenario())
    emu.proc.send_signal(signal.SIGCONT)
    time.sleep(1.0)  # the emulator reads what waited in the ptys
    final = emu.stop()
    print(f"down after {down_after:.2f} s, worst write buffer {worst} B, close {closed_in * 1e3:.0f} ms, counts {counts}")
    assert down_after < options.status_timeout_s + 2.0
    assert not down.up and ("backlog" in down.detail or "no STATUS" in down.detail or "answered" in down.detail)
    assert worst <= options.max_write_buffer + STOP_HEADROOM + codec.MAX_WIRE  # bounded, STOPs included
    assert counts["write_stall"] >= 1 and counts["backlog_bytes_dropped"] > 0
    assert counts["dropped_backpressure"] > 0 and counts["reconnects"] >= 1
    assert closed_in < 2.0
    # what sat in the pty while the robot was stopped was old when it read it: none applied
    _assert_all_fresh(_receipts(receipts))
    assert final["dropped"]["late"] + final["dropped"]["epoch"] + final["dropped"]["latched"] > 0


def test_deaf_robot_still_sending_status_trips_the_ack_watch_and_resumes_only_through_a_new_session(pair, tmp_path):
    receipts = tmp_path / "receipts.txt"
    emu = EmulatorProcess(pair.robot, 1, "--receipt-log", str(receipts), "--deaf-after-s", "2.0")
    try:
        emu.wait_open()
        options = BluetoothLinkOptions(port=str(pair.host), robot_id=1, reconnect_min_s=0.05, reconnect_max_s=0.2)

        async def scenario():
            link = BluetoothLink("R1", options)
            await link.open()
            probe = LoopProbe().start()
            try:
                await await_for(lambda: link.health().up, 10, "the link to come up")
                epoch = link.epoch
                await _drive_until(link, probe, lambda: link.fault_counts()["ack_stall"] >= 1, 20, 0.005, "the ack watch to trip")
                tripped_at = time.monotonic()
                await _drive_until(link, probe, lambda: not link.health().up, 5, 0.005, "the link down")
                await asyncio.sleep(1.0)  # keep writing STOPs and heartbeats at a deaf robot
                probe.assert_no_stall()
                down = link.health()
                counts = dict(link.fault_counts())
                t0 = time.monotonic()
                await link.close()
                return epoch, link.epoch, down, counts, time.monotonic() - t0, tripped_at
            finally:
                await probe.stop()

        old_epoch, new_epoch, down, counts, closed_in, _ = asyncio.run(scenario())
    finally:
        final = emu.stop()
    print(f"counts {counts}; close {closed_in * 1e3:.0f} ms")
    assert not down.up
    assert counts["ack_stall"] >= 1 and counts["reconnects"] >= 1
    assert new_epoch != old_epoch  # a new session after the trip
    assert counts["foreign_session"] >= 1  # the deaf robot never heard it: still in the old one
    assert closed_in < 2.0
    assert final["epoch"] == old_epoch and final["commands_applied"] > 100
    _assert_all_fresh(_receipts(receipts))


# -- replayed frames ---------------------------------------------------------------------


class Tap:
    """Joins two pty pairs (link ↔ A … B ↔ emulator), records every frame the host writes,
    and injects bytes towards the robot on demand: a wire capture and a replay tool."""

    def __init__(self, host_side: Path, robot_side: Path) -> None:
        self.a = os.open(host_side, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.b = os.open(robot_side, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        for fd in (self.a, self.b):
            import tty

            tty.setraw(fd)
        self.captured: list[codec.Frame] = []
        self.wire: list[bytes] = []  # the encoded frames, as captured
        self._decoder = codec.StreamDecoder()
        self._inject: list[bytes] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.a, selectors.EVENT_READ)
        sel.register(self.b, selectors.EVENT_READ)
        while not self._stop.is_set():
            for key, _ in sel.select(0.005):
                try:
                    data = os.read(key.fd, 4096)
                except BlockingIOError:
                    continue
                if key.fd == self.a:
                    for frame in self._decoder.feed(data):
                        with self._lock:
                            self.captured.append(frame)
                            self.wire.append(codec.cobs_encode(codec.pack_frame(
                                frame.type, frame.robot_id, frame.seq, frame.time_us, frame.epoch, frame.payload)) + b"\x00")
                    os.write(self.b, data)
                else:
                    os.write(self.a, data)
            with self._lock:
                pending, self._inject = self._inject, []
            for data in pending:
                os.write(self.b, data)

    def inject(self, data: bytes) -> None:
        with self._lock:
            self._inject.append(data)

    def frames(self, *types: int) -> list[bytes]:
        with self._lock:
            return [w for f, w in zip(self.captured, self.wire) if not types or f.type in types]

    def pairs(self) -> list[bytes]:
        """Each captured RESUME with the COMMAND after it, as the host wrote them."""
        with self._lock:
            items = list(zip(self.captured, self.wire))
        return [w + items[i + 1][1] for i, (f, w) in enumerate(items[:-1])
                if f.type == FrameType.RESUME and items[i + 1][0].type == FrameType.COMMAND]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        os.close(self.a)
        os.close(self.b)


def test_replayed_frames_never_move_the_robot_alone_in_pairs_after_a_resume_and_after_a_reconnect(tmp_path):
    link_side, robot_side = PtyPair(tmp_path / "a"), PtyPair(tmp_path / "b")
    for p in (link_side, robot_side):
        p.host.parent.mkdir()
        p.start()
    receipts = tmp_path / "receipts.txt"
    tap = Tap(link_side.robot, robot_side.host)
    emu = EmulatorProcess(robot_side.robot, 1, "--receipt-log", str(receipts))
    try:
        emu.wait_open()
        options = BluetoothLinkOptions(port=str(link_side.host), robot_id=1)

        async def still(seconds: float = 0.4) -> tuple[float, int]:
            """Where the robot is and how many commands it applied, after it had time to act."""
            await asyncio.sleep(seconds)
            latest = emu.latest()
            return latest["x"], latest["commands_applied"]

        async def run_link(ticks: int) -> BluetoothLink:
            link = BluetoothLink("R1", options)
            await link.open()
            await await_for(lambda: link.health().up, 10, "the link to come up")
            for k in range(ticks):
                link.send(command(k, 0.2, 0.0))
                await asyncio.sleep(0.005)
            link.stop()
            await await_for(lambda: (emu.latest() or {}).get("latched"), 10, "the robot to latch")
            return link

        async def scenario():
            sent = 0
            link = await run_link(100)
            sent += 100
            # 1. replayed alone: every captured COMMAND, after the host went quiet for 1 s
            await asyncio.sleep(1.0)
            x0, applied0 = await still()
            tap.inject(b"".join(tap.frames(FrameType.COMMAND)))
            x1, applied1 = await still()
            # 2. as (RESUME, COMMAND) pairs, the attack
            tap.inject(b"".join(tap.pairs()))
            x2, applied2 = await still()
            # 3. after a RESUME: the host resumes and stops again; the newest pair replayed
            for k in range(50):
                link.send(command(k, 0.2, 0.0))
                await asyncio.sleep(0.005)
            sent += 50
            link.stop()
            await await_for(lambda: emu.latest()["latched"], 10, "the robot to latch")
            x3, applied3 = await still()
            tap.inject(tap.pairs()[-1] + b"".join(tap.frames(FrameType.COMMAND)[-20:]))
            x4, applied4 = await still()
            # 4. after a reconnect: a new link (a new session) drives, stops; everything replayed
            await link.close()
            old_epoch = link.epoch
            link = await run_link(60)
            sent += 60
            x5, applied5 = await still()
            tap.inject(b"".join(tap.frames()))  # every frame of both sessions, STOPs and RESUMEs too
            await asyncio.sleep(0.5)
            x6, applied6 = await still()
            # the replayed STOPs of the old session latched the robot into it: the host re-opens
            # its session and resumes on a fresh challenge
            await await_for(lambda: link.health().up and link.fault_counts()["foreign_session"] >= 1, 10,
                            "the host to notice and re-open its session")
            counts = dict(link.fault_counts())
            await link.close()
            return sent, old_epoch, [(x0, applied0), (x1, applied1), (x2, applied2), (x3, applied3), (x4, applied4),
                                     (x5, applied5), (x6, applied6)], counts

        sent, old_epoch, marks, counts = asyncio.run(scenario())
    finally:
        final = emu.stop()
        tap.close()
        link_side.kill()
        robot_side.kill()
    print(f"marks {marks}\nrobot dropped {final['dropped']}\nhost counts {counts}")
    (x0, a0), (x1, a1), (x2, a2), (x3, a3), (x4, a4), (x5, a5), (x6, a6) = marks
    still = 1e-6  # [m] what is left of the spin-down after a stop (motor lag τ = 20 ms)
    assert a1 == a0 and a2 == a0 and abs(x2 - x0) < still and abs(x1 - x0) < still  # alone, in pairs
    assert a4 == a3 and abs(x4 - x3) < still  # after a RESUME
    assert a6 == a5 and abs(x6 - x5) < still  # after a reconnect
    # only the host's own commands (the per-phase checks above show no replay added any); on a
    # busy machine some of them arrive later than the freshness window and are dropped as late
    assert sent // 2 <= final["commands_applied"] <= sent
    _assert_all_fresh(_receipts(receipts))
    dropped = final["dropped"]
    assert dropped["stale"] >= 100 + 2 + 22  # phases 1-3 (commands, the pair, pair + 20): out of the window
    # phase 4: the replayed STOP of the old session re-opened it at the robot (latched, a new
    # challenge), so its RESUMEs were refused and its COMMANDs fell on a latched robot
    assert dropped["challenge"] >= 1 and dropped["latched"] + dropped["epoch"] + dropped["late"] >= 150
    assert counts["foreign_session"] >= 1 and counts["robot_dropped"] >= sum(dropped.values()) - 50


# -- the daemon ----------------------------------------------------------------------------


def test_labctl_run_with_a_sigstopped_bluetooth_robot_keeps_the_others_and_exits_on_sigterm(tmp_path):
    data = yaml.safe_load((PROFILES / "lab-vicon-bluetooth-exp1-adrc.yaml").read_text())
    data["drivers"]["pose_source"] = {"driver": "mock"}
    data["drivers"]["bodies"] = {}
    data["drivers"]["preflight_timeout_s"] = 20.0
    procs: list[subprocess.Popen] = []
    emus: dict[str, EmulatorProcess] = {}
    pairs: list[PtyPair] = []
    daemon = None
    try:
        links = []
        for i, r in enumerate(data["robots"]):
            folder = tmp_path / r["name"]
            folder.mkdir()
            ptys = PtyPair(folder)
            ptys.start()
            pairs.append(ptys)
            links.append({"robot": r["name"], "driver": "bluetooth", "port": str(ptys.host), "robot_id": i + 1})
            emus[r["name"]] = EmulatorProcess(ptys.robot, i + 1, "--name", r["name"])
        for emu in emus.values():
            emu.wait_open()
        data["drivers"]["links"] = links
        profile_path = tmp_path / "bt.yaml"
        profile_path.write_text(yaml.safe_dump(data))
        out = tmp_path / "sessions"
        daemon = subprocess.Popen(
            [str(Path(sys.executable).parent / "labctl"), "run", str(profile_path), "--duration", "60", "--out", str(out),
             "--no-keyboard"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
        )
        procs.append(daemon)

        def applied(name: str) -> int:
            return (emus[name].latest() or {}).get("commands_applied", 0)

        wait_for(lambda: all(applied(n) > 200 for n in emus), 40, "every robot to be driven")
        victim = emus["R1"]  # the tail of the chain R3 → R2 → R1: its stop stops nobody else
        victim.proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)  # the link goes down (no STATUS), the daemon stops R1
        before = {n: applied(n) for n in ("R2", "R3")}
        time.sleep(2.0)
        after = {n: applied(n) for n in ("R2", "R3")}
        assert daemon.poll() is None
        t0 = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(10)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the daemon ignored SIGTERM for 10 s with a SIGSTOPped robot (bound: 2 s)")
        exit_s = time.monotonic() - t0
        _, err = daemon.communicate(timeout=10)
    finally:
        for emu in emus.values():
            if emu.proc.poll() is None:
                emu.proc.send_signal(signal.SIGCONT)
            emu.stop()
        stop_processes(procs)
        for ptys in pairs:
            ptys.kill()
    print(f"SIGTERM → exit {daemon.returncode} in {exit_s:.2f} s; R2/R3 commands over 2 s: "
          f"{ {n: after[n] - before[n] for n in after} }\n{err[-1500:]}")
    for name in ("R2", "R3"):
        assert after[name] - before[name] > 100, name  # ~400 at 200 Hz: they keep their ticks
    assert daemon.returncode == 143, err[-3000:]
    assert exit_s < 10.0  # the whole process, interpreter teardown included, on a busy machine
    folder = next(p for p in out.iterdir() if (p / "session.json").is_file())
    meta = json.loads((folder / "session.json").read_text())
    assert meta["status"] == "interrupted", meta["status"]
    assert meta["stop_latency_s"] < 0.5  # SIGTERM honoured: every robot sent its stop
    assert meta["shutdown_s"] < 2.0  # links (the stalled one too), source and telemetry closed
