"""A robot process on the Zenoh bus: the robot end of KEYS.md, with emulated motion.

    python -m labctl.drivers.zenoh_bus.robot --robot R1 --lab lab \\
        --connect tcp/127.0.0.1:7460 --pose 0,0,0
    python -m labctl.drivers.zenoh_bus.robot --robot R1 --pose 0,0,0 --robot R2 --pose 0.3,0,0 ...

Several ``--robot``: one process emulates them all on one Zenoh session, stepped together (a
bench's hardware stand-ins as a few processes instead of one per robot); each robot keeps its
own keys, watchdog, stale rule, counters and summary line, exactly as if alone.

It declares its liveliness token ``labctl/<lab>/robot/<robot>/alive``, takes commands from
``.../cmd``, integrates its motion with :class:`labctl.sim.plant.Plant` (one plant for the
process's robots, fixed step ``--rate`` Hz), and publishes

* ``.../status`` — at once for every valid command (``seq_ack`` = its seq, so the host measures
  the round trip; ``--ack-every N``: for every Nth command and every stop, the heartbeat carrying
  the newest seq between) and every ``--status-period`` seconds;
* ``labctl/<lab>/pose/<robot>`` — its pose every step, as a motion-capture bridge would; with
  several robots, all of them in one sample ``labctl/<lab>/poses/<first robot>`` instead (one
  put per step, one receive per step for every subscriber; ``--pose-singles``: one per robot).

Watchdog: no valid command for ``--watchdog`` seconds (0.25 s, KEYS.md) → wheels commanded to
zero and ``stopped: true``. A ``stop: true`` command stops it too. A command that arrives later
than the watchdog (``--stale-after``) beyond the quickest recent one is stale (:class:`StaleCommands`:
e.g. held in a sender's buffer through a partition): counted, not applied, not acked; a
sender not yet confirmed (a new epoch, or any sender of a fresh robot process) has its moving
commands held until its baseline has formed (``unconfirmed``; KEYS.md, 0.1 s from another host).
Undecodable or non-finite commands are counted by cause (first of each cause reported on
stderr) and ignored.
SIGTERM/SIGINT: a final stopped status, token undeclared, session closed (waited for at most
0.3 s; a close still under way then is left behind by ``os._exit``), exit 0.

Exposure: scouting is off unless ``--scouting`` (warned); a ``--listen`` beyond loopback is refused
(exit 2) unless it is a mutual-TLS endpoint or ``--insecure-listen`` accepts the risk (warned):
the robot checks nobody who connects to it, and a peer that reaches it can command it.

On a lab with access control, run it as the robot's device (``--mode client --user robot-r1
--password-env VAR``, an entry with ``robot: R1``): it may then publish only its own pose, status
and token and receives only its own commands (docs/zenoh-access-control.md).

``--stats-out PATH`` writes, at exit, a JSON summary: counters, the one-way command latency
``t_receive − t`` of every command [s] (valid on one host: both ends use CLOCK_MONOTONIC),
the process's CPU time, and every command it applied ``[arrival [s, monotonic], t, v, ω, stop]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import signal
import sys
import threading
import time

import zenoh

from labctl.core.control import WheelGeometry
from labctl.core.kinematics import Pose
from labctl.runtime.ports import DriverError
from labctl.sim.plant import Plant, PlantConfig

from . import codec
from .session import CLOSE_TIMEOUT_S, _close_quietly, add_auth_arguments, auth_overlay, open_session

WATCHDOG_S = 0.25


def _pose(text: str) -> Pose:
    try:
        x, y, theta = (float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected x,y,theta in metres and radians, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise argparse.ArgumentTypeError(f"pose {text!r} is not finite")
    return Pose(x, y, theta)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m labctl.drivers.zenoh_bus.robot", description=__doc__.split("\n")[0])
    p.add_argument("--robot", action="append", required=True,
                   help="the <robot> chunk of its keys (repeatable: several robots in one process, one session)")
    p.add_argument("--lab", default="lab")
    p.add_argument("--mode", choices=["peer", "client"], default="peer")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    p.add_argument("--listen", action="append", default=[],
                   help="Zenoh endpoint (repeatable); beyond loopback only with mutual TLS or --insecure-listen")
    p.add_argument("--scouting", action="store_true",
                   help="multicast and gossip scouting on (off by default: it answers on every interface; warned)")
    p.add_argument("--no-scouting", action="store_true", help="scouting off (the default; kept for older command lines)")
    p.add_argument("--insecure-listen", action="store_true",
                   help="accept --listen beyond loopback without authentication (warned)")
    add_auth_arguments(p)
    p.add_argument("--pose", type=_pose, action="append", default=[],
                   help="initial x,y,theta [m, m, rad] (repeatable: one per --robot, in order; default 0,0,0)")
    p.add_argument("--rate", type=float, default=200.0, help="integration and pose rate [Hz]")
    p.add_argument("--status-period", type=float, default=0.05, help="status heartbeat period [s]")
    p.add_argument("--watchdog", type=float, default=WATCHDOG_S, help="stop after this long without a command [s]")
    p.add_argument("--stale-after", type=float, default=None,
                   help="a command arriving this much later than the quickest recent one is not applied [s] "
                        "(default: the watchdog; 0: off)")
    p.add_argument("--wheel-radius", type=float, default=0.045)
    p.add_argument("--wheel-base", type=float, default=0.25)
    p.add_argument("--wheel-speed-max", type=float, default=30.0)
    p.add_argument("--noise-m", type=float, default=0.0, help="pose position noise [m]")
    p.add_argument("--noise-rad", type=float, default=0.0, help="pose heading noise [rad]")
    p.add_argument("--battery-v", type=float, default=12.0)
    p.add_argument("--no-express", dest="express", action="store_false",
                   help="let Zenoh batch this process's pose and status messages (a bench's stand-ins for several "
                        "robots: one write per step instead of one per message; up to Zenoh's batching time later)")
    p.add_argument("--ack-every", type=int, default=1,
                   help="acknowledge every Nth valid command at once (stops always), the others with the next heartbeat "
                        "(the host's loss count is exact from rx; its round trip is measured on the acknowledged ones); "
                        "N commands must take less than the host's status timeout (0.25 s)")
    p.add_argument("--pose-singles", action="store_true",
                   help="several robots: publish each robot's pose on its own key (default: one batch per step)")
    p.add_argument("--stats-out", default=None,
                   help="write a JSON summary here at exit (several robots: a path with {robot}, one file each)")
    args = p.parse_args(argv)
    args.robot = list(dict.fromkeys(args.robot))
    if args.pose and len(args.pose) != len(args.robot):
        p.error(f"--pose: {len(args.pose)} given for {len(args.robot)} robots (one per --robot, or none)")
    args.poses = args.pose or [Pose(0.0, 0.0, 0.0)] * len(args.robot)
    if len(args.robot) > 1 and args.user:
        p.error("--user: one robot per process on a lab with access control (each device authenticates as its robot)")
    if len(args.robot) > 1 and args.stats_out and "{robot}" not in args.stats_out:
        p.error("--stats-out: with several robots the path needs {robot} (one file per robot)")
    if not args.rate > 0 or not args.status_period > 0 or not args.watchdog > 0 or args.ack_every < 1:
        p.error("--rate, --status-period, --watchdog and --ack-every must be positive")
    if args.scouting and args.no_scouting:
        p.error("--scouting and --no-scouting: give one")
    if not (args.connect or args.listen or args.scouting):
        p.error("give --connect (the lab's router or daemon) or --listen; scouting is off by default (--scouting)")
    for problem in exposure_problems(args):
        if not args.insecure_listen:
            p.error(f"{problem}; fix: {LISTEN_FIX}")
    return args


LISTEN_FIX = ("listen on loopback (tcp/127.0.0.1:<port>) or connect out to the lab's router with --connect (which "
              "enforces access control), or a tls/ listen endpoint with enable_mtls=true and a root CA "
              "(client certificates), or accept the risk with --insecure-listen")


def listen_authentication(endpoint: str) -> str | None:
    """How a ``--listen`` endpoint authenticates whoever connects, or None: only mutual TLS (a
    ``tls/`` endpoint whose ``#`` configuration asks for client certificates against a root CA).
    The robot's ``--user`` presents credentials to the lab; it checks nobody's."""
    proto, _, rest = endpoint.partition("/")
    config = dict(item.partition("=")[::2] for item in rest.partition("#")[2].split(";") if item)
    if proto == "tls" and config.get("enable_mtls", "").strip().lower() == "true" and config.get("root_ca_certificate_file"):
        return "mutual TLS (client certificates)"
    return None


def exposure_problems(args: argparse.Namespace) -> list[str]:
    """One message per ``--listen`` endpoint reachable beyond loopback without authentication
    (:func:`labctl.security.endpoint_scope`), what it reaches and the risk."""
    from labctl.security import RISK, endpoint_scope

    out = []
    for endpoint in args.listen:
        beyond = endpoint_scope(endpoint)
        if beyond is not None and listen_authentication(endpoint) is None:
            out.append(f"--listen {endpoint!r} listens on {beyond} with no authentication: {RISK}")
    return out


def exposure_warnings(args: argparse.Namespace) -> list[str]:
    """The risks this command line accepts, one line each (printed at start)."""
    out = [f"--insecure-listen: {problem}" for problem in exposure_problems(args)]
    if args.scouting:
        out.append("--scouting: multicast scouting (udp/224.0.0.224:7446) answers on every interface and links to "
                   "whatever answers, with no authentication; give --connect instead")
    return out


REPLAYED = "replayed"
OLD_SENDER = "old_sender"
STALE = "stale"
UNCONFIRMED = "unconfirmed"
FORM_S = 0.1
"""A new sender's moving commands are held until its commands sent over this long [s] arrived
consistently with their stamps (:class:`StaleCommands`): the latency it adds to a fresh start."""
FORM_JITTER_S = 0.05
"""Consistent: each within this much [s] of the quickest one's ``arrival − t``."""
FORM_COUNT = 3
FORM_LIMIT = 1024


class SenderOrder:
    """Replayed commands and commands of a sender already replaced (KEYS.md: cmd.epoch).

    Each link stamps its commands with its own random ``epoch`` and a ``seq`` that grows by one
    per command. A command that moves the robot must be newer than the last one of its sender:
    a ``seq`` not above it is a replay (``REPLAYED``). A new epoch is a new sender (a restarted
    daemon or agent): the *candidate* (its moving commands are held until the robot confirms
    their timing, :class:`StaleCommands`), which takes over by :meth:`take_over`; the epochs of
    the last ``remembered`` senders are kept, and a command of one of those is refused
    (``OLD_SENDER``). Stops are never refused (stopping is the safe direction). Commands without
    an epoch (0: an older sender) are judged only by the stale rule, as before.
    """

    def __init__(self, remembered: int = 16) -> None:
        self.remembered = remembered
        self.epoch = 0
        self.candidate = 0
        """The newest unknown epoch whose moving commands arrived, until it takes over (0: none)."""
        self._candidate_seq = 0
        self._last: dict[int, int] = {}  # epoch → its newest seq, oldest sender first

    def check(self, epoch: int, seq: int, stop: bool) -> tuple[str | None, bool]:
        """(why the command must not move the robot or None, whether its sender is a new
        candidate: its timing must be confirmed from here on)."""
        if epoch == 0:
            return None, False
        last = self._last.get(epoch)
        if last is None:
            if stop:  # applied, but a stop does not make its sender the robot's (a replayed one would)
                return None, False
            if epoch == self.candidate and seq <= self._candidate_seq:
                return REPLAYED, False
            new = epoch != self.candidate
            self.candidate, self._candidate_seq = epoch, seq
            return None, new
        if stop:
            return None, False
        if epoch != self.epoch:
            return OLD_SENDER, False
        if seq <= last:
            return REPLAYED, False
        self._last[epoch] = seq
        return None, False

    def take_over(self) -> None:
        """The candidate becomes the robot's sender (its timing was confirmed)."""
        self._last[self.candidate] = self._candidate_seq
        self.epoch, self.candidate = self.candidate, 0
        while len(self._last) > self.remembered:
            del self._last[next(iter(self._last))]


class StaleCommands:
    """Which commands of one sender arrive too late to apply, without synchronised clocks.

    A command's ``arrival − cmd.t`` is its one-way delay plus the constant difference of the
    two clocks; its excess over the smallest such value of the last one to two windows of
    ``window_s`` [s] is how much later than the quickest recent command it arrived. More than
    ``max_age_s`` [s] is stale (``STALE``: e.g. held in the sender's TCP buffer while a link was
    cut, then delivered in a burst when it healed). Clock drift over a window is microseconds.

    That baseline needs commands known to be fresh: until it has formed, a moving command is
    held (``UNCONFIRMED``; stops pass). It forms from at least ``FORM_COUNT`` commands sent over
    ``FORM_S`` whose ``arrival − t`` lie within ``FORM_JITTER_S`` of the quickest of them: they
    arrived as fast as their stamps advanced. A burst held through a partition arrives much
    faster than its stamps advance (its stamps span far more than its arrivals), so it never
    forms a baseline alone; the fresh commands after it do, and the burst is then stale. A
    command stamped on the robot's own clock (``same_clock``: ``cmd.clock`` is the robot's
    :data:`codec.CLOCK_DOMAIN`) has a known age: more than ``max_age_s`` is stale, else it is
    applied at once (no hold). For senders without an epoch a ``seq`` that goes back (a new
    sender) starts the baseline again.
    """

    def __init__(self, max_age_s: float, window_s: float = 30.0) -> None:
        self.max_age_s = max_age_s
        self.window_s = window_s
        self.jitter_s = min(FORM_JITTER_S, max_age_s)
        self._seq = 0
        self._restart()

    def _restart(self) -> None:
        self._min = self._previous_min = math.inf
        self._window_start = -math.inf
        self.formed = False
        self._forming: list[tuple[float, float]] = []  # (t, arrival − t) of the consistent commands

    def stale(self, arrival_s: float, sent_s: float, seq: int, ordered: bool = False, stop: bool = False,
              same_clock: bool = False) -> str | None:
        """Why the command must not be applied (``STALE``, ``UNCONFIRMED``) or None. ``ordered``:
        the command has an epoch (:class:`SenderOrder` decides who sends), so a seq that goes
        back (a replayed stop) does not start the baseline again."""
        if not ordered and seq <= self._seq:
            self._restart()
        self._seq = seq
        offset = arrival_s - sent_s
        if same_clock and offset >= -self.jitter_s:
            if offset > self.max_age_s:
                return STALE
            self.formed = True
        elif not self.formed:
            return self._form(arrival_s, sent_s, offset, stop)
        elif offset - min(self._min, self._previous_min) > self.max_age_s:
            return STALE
        self._note(arrival_s, offset)
        return None

    def _form(self, arrival_s: float, sent_s: float, offset: float, stop: bool) -> str | None:
        quickest = min(offset, min((o for _, o in self._forming), default=math.inf))
        if offset <= quickest + self.jitter_s:
            kept = [c for c in self._forming[-FORM_LIMIT:] if c[1] <= quickest + self.jitter_s]
            self._forming = kept + [(sent_s, offset)]
            if len(self._forming) >= FORM_COUNT and sent_s - min(t for t, _ in self._forming) >= FORM_S:
                self.formed, self._forming = True, []
                self._note(arrival_s, quickest)
                return None
        return None if stop else UNCONFIRMED

    def _note(self, arrival_s: float, offset: float) -> None:
        if arrival_s - self._window_start > self.window_s and math.isfinite(self._min):
            self._previous_min, self._min, self._window_start = self._min, math.inf, arrival_s
        self._min = min(self._min, offset)


class EmulatedRobot:
    """One emulated robot's end of the bus: its keys, newest command, watchdog, stale rule and
    counters (see the module docstring). Its motion lives in the process's shared plant."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        self.args = args
        self.name = name
        self.keys = {leaf: codec.robot_key(args.lab, name, leaf) for leaf in ("cmd", "status", "alive")}
        self.pose_key = codec.pose_key(args.lab, name)
        self._lock = threading.Lock()
        self._cmd: codec.Command | None = None  # newest valid command
        self._cmd_at = -math.inf  # its arrival [s, monotonic]
        self._seq_ack = 0
        self.stopped = True
        self.rx = 0
        self.rejected: dict[str, int] = {}
        self.latencies: list[float] = []
        self.received: list[tuple[float, float, float, float, bool]] = []
        stale_after = args.watchdog if args.stale_after is None else args.stale_after
        self.stale = StaleCommands(stale_after) if stale_after > 0 else None
        self.order = SenderOrder()
        self._candidate: StaleCommands | None = None
        """The stale rule of the sender order's candidate (a new epoch), until it takes over."""
        self._keep_latencies = args.stats_out is not None
        self._state = None  # its _RobotPlant (wheel speeds for the status)
        self._status_pub = None
        self._pose_pub = None
        self._declared: list = []
        self.next_status = -math.inf

    def declare(self, session: zenoh.Session, state, own_pose: bool = True) -> None:
        """Token, status and (``own_pose``) pose publishers (DROP: never stall; express unless
        --no-express), command subscriber."""
        drop, express = zenoh.CongestionControl.DROP, self.args.express
        self._state = state
        token = session.liveliness().declare_token(self.keys["alive"])
        self._status_pub = session.declare_publisher(self.keys["status"], congestion_control=drop, express=express)
        if own_pose:
            self._pose_pub = session.declare_publisher(self.pose_key, congestion_control=drop, express=express)
        subscriber = session.declare_subscriber(self.keys["cmd"], self._on_cmd)
        self._declared = [e for e in (subscriber, self._pose_pub, self._status_pub, token) if e is not None]

    def undeclare(self) -> None:
        for entity in self._declared:
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass
        self._declared = []
        self._status_pub = self._pose_pub = None

    # -- Zenoh callback ------------------------------------------------------------------
    def _on_cmd(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        now = time.monotonic()
        try:
            cmd = codec.decode_command(sample.payload.to_bytes())
        except codec.PayloadError as exc:
            self._reject(exc.cause, f"robot {self.name}: rejected a command ({exc}); counting further ones")
            return
        refused, new_sender = self.order.check(cmd.epoch, cmd.seq, cmd.stop)
        if refused is not None:
            self._reject(refused, f"robot {self.name}: a command {'seen before' if refused == REPLAYED else 'of a replaced sender'} "
                                  f"(epoch {cmd.epoch}, seq {cmd.seq}): not applied; counting further ones")
            return
        if (why := self._timing(now, cmd, new_sender)) is not None:
            self._reject(why, f"robot {self.name}: a command arrived {now - cmd.t:.3f} s after it was sent "
                              "(later than the watchdog beyond the quickest recent one): not applied; counting further ones"
                         if why == STALE else
                         f"robot {self.name}: a new sender's moving command (epoch {cmd.epoch}, seq {cmd.seq}) held until "
                         f"its commands arrive as their stamps advance ({FORM_S:g} s of them): not applied; counting further ones")
            return
        with self._lock:  # arrival order is the host's order (one publisher, one reliable link)
            self._cmd, self._cmd_at, self._seq_ack = cmd, now, cmd.seq
            self.rx += 1  # with seq_ack: a status between the two would count a command lost
        if self._keep_latencies and len(self.latencies) < 1_000_000:
            self.latencies.append(now - cmd.t)
            self.received.append((now, cmd.t, cmd.v, cmd.omega, cmd.stop))
        if cmd.stop or self.rx % self.args.ack_every == 0:
            self.publish_status()

    def _timing(self, now: float, cmd: codec.Command, new_sender: bool) -> str | None:
        """The stale rule's verdict on a command that passed the sender order: the robot's
        sender's commands against its baseline, a candidate sender's against its own (which
        becomes the robot's once a moving command passes: the candidate takes over), and a stop
        of another sender passes (no clock of ours)."""
        if self.stale is None:  # the stale rule is off (--stale-after 0): a new sender takes over at once
            if cmd.epoch != 0 and cmd.epoch == self.order.candidate and not cmd.stop:
                self.order.take_over()
            return None
        same_clock = bool(cmd.clock) and cmd.clock == codec.CLOCK_DOMAIN
        if cmd.epoch == 0 or cmd.epoch == self.order.epoch:
            return self.stale.stale(now, cmd.t, cmd.seq, cmd.epoch != 0, cmd.stop, same_clock)
        if cmd.epoch != self.order.candidate:  # a stop of another sender: applied
            return None
        if new_sender or self._candidate is None:
            self._candidate = StaleCommands(self.stale.max_age_s, self.stale.window_s)
        why = self._candidate.stale(now, cmd.t, cmd.seq, True, cmd.stop, same_clock)
        if why is None and not cmd.stop:
            self.order.take_over()
            self.stale, self._candidate = self._candidate, None
        return why

    def _reject(self, cause: str, message: str) -> None:
        count = self.rejected.get(cause, 0) + 1
        self.rejected[cause] = count
        if count == 1:
            print(message, file=sys.stderr, flush=True)

    def publish_status(self) -> None:
        pub, s = self._status_pub, self._state
        if pub is None or s is None:
            return
        with self._lock:
            seq_ack, rx = self._seq_ack, self.rx
        status = codec.Status(
            seq_ack, time.monotonic(), self.args.battery_v, s.w_right, s.w_left, self.stopped, rx,
            sum(self.rejected.values()),
        )
        try:
            pub.put(codec.encode_status(status))
        except zenoh.ZError:
            pass

    # -- the process's step --------------------------------------------------------------
    def wheels(self, now: float) -> tuple[float, float]:
        """The (v [m/s], ω [rad/s]) to apply at ``now`` [s]: zero when stopped or past the watchdog."""
        with self._lock:
            cmd, cmd_at = self._cmd, self._cmd_at
        self.stopped = cmd is None or cmd.stop or now - cmd_at > self.args.watchdog
        return (0.0, 0.0) if self.stopped else (cmd.v, cmd.omega)

    def publish_pose(self, frame: int, pose: Pose, now: float) -> None:
        """Its pose on its own key (when it has one) and the status heartbeat when due."""
        pub = self._pose_pub
        if pub is not None:
            pub.put(codec.encode_pose(frame, pose.x, pose.y, pose.theta, capture_time=now))
        if now >= self.next_status:
            self.next_status = now + self.args.status_period
            self.publish_status()

    def summary(self, frames: int, wall: float, cpu: float) -> dict:
        """The JSON summary of the module docstring (CPU and RSS: the whole process's)."""
        return {
            "robot": self.name, "rx": self.rx, "rejected": self.rejected, "steps": frames, "wall_s": wall, "cpu_s": cpu,
            "maxrss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
        }


class RobotProcess:
    """One process emulating one or several robots on one Zenoh session, stepped together (see
    the module docstring): each robot keeps its own keys, watchdog and counters."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.names = list(args.robot)
        self.h = 1.0 / args.rate
        geometry = WheelGeometry(args.wheel_radius, args.wheel_base, args.wheel_speed_max)
        config = PlantConfig(h=self.h, substeps=2, position_noise_m=args.noise_m, heading_noise_rad=args.noise_rad)
        self.plant = Plant(config, {name: (pose, geometry) for name, pose in zip(self.names, args.poses)})
        self.robots = [EmulatedRobot(name, args) for name in self.names]
        self._running = True
        self._batch_pub = None
        """One publisher of all robots' poses (``poses/<first>``), or None: each robot its own key."""
        self.closing: threading.Thread | None = None
        """The session's close, left to finish in its thread when it took longer than CLOSE_TIMEOUT_S."""

    def request_stop(self, *_args) -> None:
        self._running = False

    def _step(self, frame: int, now: float) -> None:
        self.plant.apply({r.name: r.wheels(now) for r in self.robots})
        self.plant.advance()
        poses = self.plant.measure()
        if self._batch_pub is not None:
            self._batch_pub.put(codec.encode_pose_batch(
                {name: (frame, now, p.x, p.y, p.theta) for name, p in poses.items()}))
        for r in self.robots:
            r.publish_pose(frame, poses[r.name], now)

    def run(self) -> int:
        args = self.args
        for warning in exposure_warnings(args):
            print(f"robot {', '.join(self.names)}: warning: {warning}", file=sys.stderr, flush=True)
        session = open_session(args.mode, args.listen, args.connect, args.scouting, args.scouting, auth_overlay(args))
        batched = len(self.robots) > 1 and not args.pose_singles
        if batched:
            self._batch_pub = session.declare_publisher(
                codec.pose_batch_key(args.lab, self.names[0]), congestion_control=zenoh.CongestionControl.DROP,
                express=args.express)
        for r in self.robots:
            r.declare(session, self.plant.robots[r.name], own_pose=not batched)
        for name in self.names:
            print(f"ready {name}", flush=True)
        t0 = time.monotonic()
        cpu0 = time.process_time()
        frame = 0
        next_step = time.monotonic()
        try:
            while self._running:
                frame += 1
                self._step(frame, time.monotonic())
                next_step += self.h
                delay = next_step - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.1:  # fell far behind (suspended?): resynchronise instead of racing
                    next_step = time.monotonic()
        finally:
            for r in self.robots:
                r.stopped = True
                r.publish_status()
            wall = time.monotonic() - t0
            cpu = time.process_time() - cpu0
            for r in self.robots:
                r.undeclare()
            if self._batch_pub is not None:
                try:
                    self._batch_pub.undeclare()
                except zenoh.ZError:
                    pass
                self._batch_pub = None
            closer = threading.Thread(target=_close_quietly, args=(session,), daemon=True)
            closer.start()
            closer.join(CLOSE_TIMEOUT_S)  # Zenoh waits 10 s for a host that stopped reading: do not
            self.closing = closer
        for r in self.robots:
            summary = r.summary(frame, wall, cpu)
            if args.stats_out:
                path = args.stats_out.replace("{robot}", r.name)
                partial = f"{path}.partial"
                with open(partial, "w") as f:
                    json.dump({**summary, "latencies_s": r.latencies, "received": r.received}, f)
                os.replace(partial, path)  # a reader never sees half a file, even if this process is killed now
            print(json.dumps(summary), flush=True)
        return 0


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    robot = RobotProcess(args)
    signal.signal(signal.SIGTERM, robot.request_stop)
    signal.signal(signal.SIGINT, robot.request_stop)
    try:
        code = robot.run()
    except DriverError as exc:
        print(f"robot {', '.join(args.robot)}: {exc}", file=sys.stderr, flush=True)
        return 2
    if robot.closing is not None and robot.closing.is_alive():
        # a close returning while the interpreter finalizes re-takes the GIL and aborts the process: leave without it
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
