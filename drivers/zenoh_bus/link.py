"""``ZenohLink``: a robot link over Zenoh (keys and payloads in KEYS.md).

* ``send``/``stop`` put one ``cmd`` sample per call on ``labctl/<lab>/robot/<robot>/cmd``
  through a declared publisher (congestion control DROP, priority REAL_TIME, express unless
  the options say ``express: false``): the put
  hands the bytes to Zenoh's transmission queue and returns; it never waits on the network.
  With ``ros2_cmd_vel_namespace`` the same command also goes out as a CDR Twist; with
  ``ros2`` as a ROS 2 topic for a robot on rmw_zenoh (:mod:`ros2_link`), and the link's
  liveliness is then the robot's subscription token on that topic (up while one is alive).
* The robot's ``status`` samples acknowledge commands (``seq_ack``). They wait in a bounded
  ring inside Zenoh (``STATUS_RING``; no Python runs per arriving sample, so a flood on the
  key never contends with the tick) that ``health()`` drains, ``STATUS_DRAIN_MAX`` at most per
  call. Round trip = arrival (Zenoh's stamp on arrival, ``session.arrival_time``) − the send
  time of that seq; lost commands = seqs acknowledged minus commands the robot counted
  (``rx``), or, from a robot that sends no ``rx``, the gaps in ``seq_ack``.
* The robot's liveliness token ``.../alive`` is watched (with history, so a token declared
  before ``open`` is seen): its disappearance — the robot process died or was cut off —
  takes the link down at once; so does no status for ``status_timeout_s``, and so does a
  command left unacknowledged for ``status_timeout_s`` while statuses still come (a robot
  that stopped reading its commands).
* Faults are counted by cause (:meth:`ZenohLink.fault_counts`): dropped statuses
  (``status_<cause>``, oversized ones unread), put errors, puts slower than ``SLOW_PUT_S``,
  the link going down (``down_<why>``) and a close that had to be abandoned.
* ``close`` sends a reliable final stop and undeclares in a thread it waits for at most
  ``CLOSE_STOP_TIMEOUT_S`` (then the session is marked stuck and abandoned).

The liveliness callback runs on Zenoh's threads and only writes plain attributes (atomic
under the GIL); ``health`` reads them. Transport times use ``time.monotonic`` (CLOCK_MONOTONIC, the same
axis as the robot process on one host), not the daemon's injected clock.
"""

from __future__ import annotations

import logging
import math
import secrets
import time

import zenoh

from labctl.runtime.ports import DriverError, LinkHealth, RobotCommand

from . import codec
from .options import ZenohLinkOptions
from .ros2_link import Ros2CommandPublisher
from .session import CallTimedOut, _clean, arrival_time, bounded_call, pool_of

log = logging.getLogger(__name__)

_RING = 1024  # send times kept for round-trip matching (5 s of commands at 200 Hz)
SLOW_PUT_S = 0.002
"""A ``cmd`` put taking longer than this [s] is counted (``slow_put``): Zenoh's DROP waits up to
1 ms for queue space before it drops, so a slower put means the transport is backing up."""
STATUS_RING = 64
"""Status samples Zenoh holds between two ``health()`` calls [-] (the newest are kept)."""
STATUS_DRAIN_MAX = 32
"""Status samples decoded per ``health()`` call [-], the newest; more waiting is a flood
(``status_backlog``)."""
CLOSE_STOP_TIMEOUT_S = 0.1
"""Longest wait [s] for the final stop and the undeclarations at ``close``."""


class ZenohLink:
    """The way to one robot through Zenoh; see the module docstring."""

    def __init__(self, robot: str, options: ZenohLinkOptions, shared: dict) -> None:
        self.robot = robot
        self.options = options
        self.robot_key = options.robot_key or robot
        lab = options.lab
        self.cmd_key = codec.robot_key(lab, self.robot_key, "cmd")
        self.status_key = codec.robot_key(lab, self.robot_key, "status")
        self.alive_key = codec.robot_key(lab, self.robot_key, "alive")
        self.cmd_vel_key = (
            codec.cmd_vel_key(options.ros2_cmd_vel_namespace) if options.ros2_cmd_vel_namespace else None
        )
        self._ros2 = Ros2CommandPublisher(robot, options.ros2, shared) if options.ros2 is not None else None
        if self._ros2 is not None:
            self.alive_key = self._ros2.subscribers
        self._alive_tokens: set[str] = set()
        self._shared = shared
        self._session: zenoh.Session | None = None
        self._publisher = None
        self._twist_publisher = None
        self._subscribers: list = []
        self._status_sub = None
        self._drained_at = 0.0
        self._open = False
        self._seq = 0
        self._epoch = secrets.randbits(62) + 1  # this link's identity in its commands (KEYS.md: cmd.epoch)
        self._sent_seq = [-1] * _RING
        self._sent_t = [0.0] * _RING
        # written by Zenoh callbacks
        self.alive = False
        self.alive_changed_at: float | None = None
        self.last_status: codec.Status | None = None
        self.last_status_at: float | None = None
        self.round_trip_s: float | None = None
        self.acked = 0
        self.lost = 0
        self._loss_base: tuple[int, int] | None = None  # (seq_ack, rx) of the first status counted
        self._lost_before = 0
        self.put_errors = 0
        self.dropped: dict[str, int] = {}
        self.sent = 0
        self.faults: dict[str, int] = {}
        self._up = False

    # -- lifecycle -----------------------------------------------------------------------
    async def open(self) -> None:
        if self._open:
            return
        pool = pool_of(self._shared)
        session = await pool.acquire(self.options)
        try:
            self._publisher = session.declare_publisher(
                self.cmd_key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
                express=self.options.express,
            )
            if self.cmd_vel_key is not None:
                self._twist_publisher = session.declare_publisher(
                    self.cmd_vel_key,
                    congestion_control=zenoh.CongestionControl.DROP,
                    priority=zenoh.Priority.REAL_TIME,
                    express=self.options.express,
                )
            self._status_sub = session.declare_subscriber(self.status_key, zenoh.handlers.RingChannel(STATUS_RING))
            self._subscribers.append(self._status_sub)
            self._subscribers.append(
                session.liveliness().declare_subscriber(self.alive_key, self._on_alive, history=True)
            )
            if self._ros2 is not None:
                self._ros2.declare(session)
        except zenoh.ZError as exc:
            ros2_entities = self._ros2.entities() if self._ros2 is not None else []
            self._undeclare([*self._subscribers, self._publisher, self._twist_publisher, *ros2_entities])
            self._subscribers = []
            self._publisher = self._twist_publisher = None
            await pool.release(self.options)
            raise DriverError(f"zenoh link to {self.robot}: cannot declare its keys: {_clean(exc)}") from None
        self._session = session
        self._drained_at = time.monotonic()
        self._open = True

    async def close(self) -> None:
        if not self._open:
            return
        self._open = False
        session = self._session
        entities = [*self._subscribers, self._publisher, self._twist_publisher]
        if self._ros2 is not None:
            entities += self._ros2.entities()
        twist = self._twist_publisher
        self._subscribers = []
        self._publisher = self._twist_publisher = self._status_sub = None
        self._session = None
        pool = pool_of(self._shared)
        if pool.is_stuck(session):
            self._count("close_skipped_stuck_session")
        else:
            final = self._command_bytes(self._seq + 1, -1, 0.0, 0.0, 0.0, 0.0, True)
            try:
                await bounded_call(
                    lambda: self._final_stop(session, final, twist, entities), CLOSE_STOP_TIMEOUT_S,
                    f"final stop to {self.robot}",
                )
            except CallTimedOut as exc:
                self._count("close_timed_out")
                pool.mark_stuck(session)
                log.warning("zenoh link %s: %s", self.robot, exc)
        await pool.release(self.options)

    def _final_stop(self, session: zenoh.Session, payload: bytes, twist, entities: list) -> None:
        """Blocking (a bounded thread): the reliable final stop, then undeclare everything."""
        try:
            session.put(
                self.cmd_key,
                payload,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME,
                express=True,
            )
            if twist is not None:
                twist.put(codec.encode_twist((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
            if self._ros2 is not None:
                self._ros2.final_stop(session)
        except zenoh.ZError:
            self._count("final_stop_failed")
        self._undeclare(entities)

    def _undeclare(self, entities: list) -> None:
        for entity in entities:
            if entity is not None:
                try:
                    entity.undeclare()
                except zenoh.ZError:
                    pass

    def _count(self, cause: str) -> None:
        self.faults[cause] = self.faults.get(cause, 0) + 1

    def fault_counts(self) -> dict[str, int]:
        """Faults by cause since open (running totals; never blocks)."""
        out = {f"status_{codec.cause_key(cause)}": n for cause, n in dict(self.dropped).items()}
        for cause, n in dict(self.faults).items():
            out[cause] = out.get(cause, 0) + n
        if self.put_errors:
            out["put_error"] = self.put_errors
        return out

    # -- the tick path (never blocks) ----------------------------------------------------
    def send(self, command: RobotCommand) -> None:
        c = command
        self._put(c.tick, c.v, c.omega, c.wheel_right, c.wheel_left, c.stop)

    def stop(self, command: RobotCommand) -> None:
        self._put(command.tick, 0.0, 0.0, 0.0, 0.0, True)

    def _command_bytes(self, seq: int, tick: int, v: float, omega: float, wr: float, wl: float, stop: bool) -> bytes:
        return codec.encode_command(seq, tick, time.monotonic(), v, omega, wr, wl, stop, self._epoch, codec.CLOCK_DOMAIN)

    def _put(self, tick: int, v: float, omega: float, wr: float, wl: float, stop: bool) -> None:
        publisher = self._publisher
        if not self._open or publisher is None:
            return
        self._seq = seq = self._seq + 1
        t = time.monotonic()
        payload = codec.encode_command(seq, tick, t, v, omega, wr, wl, stop, self._epoch, codec.CLOCK_DOMAIN)
        slot = seq % _RING
        self._sent_seq[slot] = seq
        self._sent_t[slot] = t
        try:
            publisher.put(payload)
            if not (math.isfinite(v) and math.isfinite(omega)):  # as encode_command: a stop
                v = omega = 0.0
            if self._twist_publisher is not None:
                self._twist_publisher.put(codec.encode_twist((v, 0.0, 0.0), (0.0, 0.0, omega)))
            if self._ros2 is not None:
                self._ros2.put(v, omega)
        except zenoh.ZError:
            self.put_errors += 1
            return
        if time.monotonic() - t > SLOW_PUT_S:
            self._count("slow_put")
        self.sent += 1

    def health(self) -> LinkHealth:
        self._drain_status()
        extra = {"alive": 1.0 if self.alive else 0.0, "acked": float(self.acked)}
        if not self._open:
            return LinkHealth(False, "closed", self.round_trip_s, self.sent, self.lost, extra)
        opts = self.options
        if opts.liveliness_required and not self.alive:
            detail = (
                f"robot process gone: liveliness token {self.alive_key} dropped"
                if self.alive_changed_at is not None
                else f"waiting for the robot's liveliness token {self.alive_key}"
            )
            return self._down("liveliness_lost", detail, extra)
        timeout = opts.status_timeout_s
        if timeout is not None:
            at = self.last_status_at
            if at is None:
                return self._down("no_status", f"no status yet on {self.status_key}", extra)
            now = time.monotonic()
            age = now - at
            if age > timeout:
                detail = f"no status on {self.status_key} for {age:.2f} s (timeout {timeout} s)"
                return self._down("status_timeout", detail, extra)
            status = self.last_status
            unacked = self._unacked_for(status.seq_ack, now)
            if unacked > timeout:
                detail = f"robot acknowledged no command for {unacked:.2f} s (timeout {timeout} s): it stopped reading"
                return self._down("commands_unacknowledged", detail, extra)
            extra["battery_v"] = status.battery_v
            extra["status_age_s"] = age
        self._up = True
        return LinkHealth(True, "ok", self.round_trip_s, self.sent, self.lost, extra)

    def _down(self, cause: str, detail: str, extra: dict) -> LinkHealth:
        if self._up:  # count transitions from up, not every tick spent down
            self._up = False
            self._count(f"down_{cause}")
        return LinkHealth(False, detail, self.round_trip_s, self.sent, self.lost, extra)

    def _unacked_for(self, seq_ack: int, now: float) -> float:
        """How long [s] the oldest command after ``seq_ack`` has waited (0 when all are acked)."""
        seq = self._seq
        if seq <= seq_ack:
            return 0.0
        if seq - seq_ack >= _RING:
            return now - self._sent_t[(seq - _RING + 1) % _RING]
        slot = (seq_ack + 1) % _RING
        return now - self._sent_t[slot] if self._sent_seq[slot] == seq_ack + 1 else 0.0

    def _drain_status(self) -> None:
        """Handle the waiting statuses, oldest first, at most the newest ``STATUS_DRAIN_MAX``
        (never blocks), each at its arrival time (``session.arrival_time``: Zenoh's stamp on
        arrival, kept between the last emptying drain and now)."""
        subscriber = self._status_sub
        if subscriber is None:
            return
        started = time.monotonic()
        wall = time.time()
        since = self._drained_at
        waiting: list[zenoh.Sample] = []
        emptied = False
        try:
            for _ in range(STATUS_RING):
                sample = subscriber.try_recv()
                if sample is None:
                    emptied = True
                    break
                waiting.append(sample)
        except zenoh.ZError:  # the session is closing
            return
        if len(waiting) > STATUS_DRAIN_MAX or not emptied:
            self._count("status_backlog")
        for sample in waiting[-STATUS_DRAIN_MAX:]:
            self._on_status(sample, arrival_time(sample, started, wall, since))
        if emptied:
            self._drained_at = started

    # -- status handling (the drain) and Zenoh callbacks (Zenoh's threads) -----------------
    def _drop(self, cause: str) -> None:
        count = self.dropped.get(cause, 0) + 1
        self.dropped[cause] = count
        if count == 1:
            log.warning("zenoh link %s: dropped a status sample (%s); counting further ones", self.robot, cause)

    def _on_status(self, sample: zenoh.Sample, now: float) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            codec.check_size(len(sample.payload))
            status = codec.decode_status(sample.payload.to_bytes())
        except codec.PayloadError as exc:
            self._drop(exc.cause)
            return
        last = self.last_status
        last_ack = last.seq_ack if last is not None else 0
        ack = status.seq_ack
        if ack > last_ack:
            slot = ack % _RING
            if self._sent_seq[slot] == ack:
                self.round_trip_s = max(now - self._sent_t[slot], 0.0)
                self.acked += 1
            if status.rx > 0:
                self._count_lost(ack, status.rx)
            elif last_ack > 0:  # no rx counter: a gap in seq_ack (lost commands or lost acks)
                self.lost += ack - last_ack - 1
        self.last_status = status
        self.last_status_at = now

    def _count_lost(self, ack: int, rx: int) -> None:
        """Commands sent between two acknowledged seqs minus those the robot counted (``rx``): exact,
        whatever acks were lost. The baseline restarts when the robot (rx) or the host (seq) restarts."""
        base = self._loss_base
        if base is None or rx < base[1] or ack < base[0]:
            self._loss_base = (ack, rx)
            self._lost_before = self.lost
            return
        self.lost = self._lost_before + max((ack - base[0]) - (rx - base[1]), 0)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        tokens = self._alive_tokens  # several with ros2 (every subscription on the topic)
        if sample.kind == zenoh.SampleKind.PUT:
            tokens.add(str(sample.key_expr))
        else:
            tokens.discard(str(sample.key_expr))
        self.alive = bool(tokens)
        self.alive_changed_at = time.monotonic()
        if not self.alive:
            log.warning("zenoh link %s: liveliness token %s dropped", self.robot, self.alive_key)
