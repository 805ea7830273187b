"""``ZenohPoseSource``: pose frames from ``labctl/<lab>/pose/<body>`` (one body per sample) and
``labctl/<lab>/poses/<sender>`` (one sender's bodies of one frame in one sample, a *batch*).

A frame is what arrived since the previous ``latest()`` call: the newest pose of every body
that sent one (a body that sent nothing is absent, and the daemon's stale-pose rule handles
it). Frame fields:

* ``frame_number``: a local counter, +1 per frame handed out;
* ``receive_time``: the *arrival* time, on the injected clock, of the oldest sample in the
  frame — from the Zenoh timestamp its session put on the sample as it arrived
  (:func:`session.arrival_time`), kept between the previous emptying drain and this one, so
  it is never later than the sample was seen;
* ``capture_time``: None — bodies come from different senders whose clocks may differ; a
  mixed frame has no single capture time (per-body capture times are in ``capture_times``);
* ``stamps``: per body, the sender's frame counter, capture time and the arrival time, for
  the safety supervisor's per-body freshness checks.

With ``ros2`` the poses come instead from ROS 2 topics on rmw_zenoh, one per body
(``geometry_msgs/msg/PoseStamped`` or ``nav_msgs/msg/Odometry`` in CDR, each topic's data key
subscribed with its own ring): heading = yaw of the orientation quaternion, capture time = the
header stamp (the sender's wall clock), sender counter = the rmw_zenoh attachment's sequence
number (the header stamp in ns when a sample has none).

Batches (not with ``ros2``, and not on a lab with access control: ``POSE_BATCHES_OFF`` in the
run's shared dict, set by :mod:`labctl.agents.access` — the policy grants ``poses/*`` to no one
but the supervisor, as an agent may see only its two bodies) wait in a ring of their own
(``BATCH_RING_CAPACITY``). A drain decodes the newest batch of each sender (older ones only
while the newer are invalid) within a budget of its own, one full batch's worth: at most
``BATCH_BYTES_MAX`` bytes parsed and ``BATCH_ENTRIES_MAX`` entries looked at, charged before
the work (a batch that does not fit what is left is dropped unread, counted as ``pose batch
beyond the drain's budget``, and its sender's older batches with it). Every body in a batch is
checked and counted exactly as a single sample of that body is (unknown body, too many bodies,
non-finite pose, …; the name first, so an unknown body costs a lookup), with the batch's
arrival time. A body's single sample of the same drain replaces its batch entry. Per-body counters go on to the safety supervisor as before, so
the replay and freshness rules are the same for batched and single poses.

Samples wait in a bounded ring inside Zenoh (``RING_CAPACITY``, the newest kept; no Python
code runs per arriving sample, so a flood never contends for the interpreter with the tick).
``latest()`` and ``bodies()`` drain it without blocking and decode, per body, newest first
until one is valid, at most ``DECODE_MAX`` payloads per call (beyond that, or a ring that was
full, is counted as ``backlog``: a flood, which may deny service but never stalls the tick).

Dropped and counted (``dropped``, by cause; each cause logged once; ``fault_counts()`` gives
the same as flat keys), never raised: payloads over ``codec.MAX_PAYLOAD_BYTES`` (unread),
payloads that are not JSON objects, missing or mistyped fields, NaN/inf poses, keys with no
body or nested below a body, bodies the profile does not name (unless
``accept_unknown_bodies``; the name is logged, the count is one cause) and, with unknown
bodies accepted, bodies beyond ``MAX_BODIES``. Every structure the drain fills is bounded by
the number of bodies or the ring, so a flood costs bounded work per call.
"""

from __future__ import annotations

import logging
import time

import zenoh

from labctl.core.kinematics import Pose
from labctl.runtime.ports import BodyStamp, DriverError, PoseFrame

from . import codec, ros2, ros2_msgs
from .options import ZenohPoseSourceOptions
from .session import CallTimedOut, _clean, arrival_time, bounded_call, pool_of

log = logging.getLogger(__name__)

CLOSE_UNDECLARE_TIMEOUT_S = 0.1
"""Longest wait [s] for the subscriber's undeclaration at ``close``."""
RING_CAPACITY = 256
"""Samples held by Zenoh between two drains [-] (the newest are kept); a drain takes them all
(~1 µs each, key checks only)."""
DECODE_MAX = 64
"""Payloads decoded per drain [-] (~5 µs each), newest first per body: a valid one ends its
body's search; a flood of invalid ones costs at most this much of a tick (``backlog``)."""
MAX_BODIES = 256
"""Most bodies one source tracks [-]; further names are dropped (``too many bodies``)."""
BATCH_RING_CAPACITY = 32
"""Pose batches held by Zenoh between two drains [-] (the newest kept)."""
BATCH_BYTES_MAX = codec.MAX_BATCH_BYTES
"""Pose batch bytes parsed per drain [bytes] (one full batch), charged before parsing."""
BATCH_ENTRIES_MAX = codec.MAX_BATCH_BODIES
"""Pose batch entries looked at per drain [-] (one full batch; a fully checked entry costs
about what a single sample's decode does), charged before the entries are checked."""
OVER_BUDGET = "pose batch beyond the drain's budget"
"""Drop cause of a batch that does not fit what is left of the drain's batch budget."""
POSE_BATCHES_OFF = "zenoh_pose_batches_off"
"""Key of the run's shared dict: when true, pose sources do not subscribe to batches."""


class ZenohPoseSource:
    """Newest pose per body from Zenoh; see the module docstring."""

    name = "zenoh"

    def __init__(
        self, options: ZenohPoseSourceOptions, clock, shared: dict, expected_bodies: set[str] | None = None
    ) -> None:
        self.options = options
        self.clock = clock
        self._shared = shared
        self.expected_bodies = None if expected_bodies is None else set(expected_bodies)
        self.selector = codec.pose_selector(options.lab)
        self._prefix = codec.pose_key(options.lab, "")
        self._ros2_bodies = options.ros2.keys() if options.ros2 is not None else None  # key -> body
        self._ros2_decode = (
            (ros2_msgs.decode_odometry if options.ros2.message == "Odometry" else ros2_msgs.decode_pose_stamped)
            if options.ros2 is not None
            else None
        )
        self._subscribers: list = []
        self._batches = None
        """The batch subscriber (None: batches not taken)."""
        self._batch_prefix = codec.pose_batch_key(options.lab, "")
        self._pending: dict[str, tuple[Pose, BodyStamp]] = {}
        self._seen: set[str] = set()
        self.capture_times: dict[str, float | None] = {}
        self._session = None
        self._started = False
        self._drained_at = 0.0
        self.frames = 0
        self.received = 0
        self.dropped: dict[str, int] = {}

    async def start(self) -> None:
        if self._started:
            return
        pool = pool_of(self._shared)
        session = await pool.acquire(self.options)
        keys = [self.selector] if self._ros2_bodies is None else list(self._ros2_bodies)
        try:
            for key in keys:
                self._subscribers.append(session.declare_subscriber(key, zenoh.handlers.RingChannel(RING_CAPACITY)))
            if self._ros2_bodies is None and not self._shared.get(POSE_BATCHES_OFF):
                key = codec.pose_batch_selector(self.options.lab)
                self._batches = session.declare_subscriber(key, zenoh.handlers.RingChannel(BATCH_RING_CAPACITY))
        except zenoh.ZError as exc:
            for subscriber in self._subscribers:
                _undeclare(subscriber)
            self._subscribers = []
            self._batches = None
            await pool.release(self.options)
            raise DriverError(f"zenoh pose source: cannot subscribe to {key}: {_clean(exc)}") from None
        self._session = session
        self._drained_at = self.clock.now()
        self._started = True

    def latest(self) -> PoseFrame | None:
        self._drain()
        if not self._pending:
            return None
        pending, self._pending = self._pending, {}
        self.frames += 1
        receive = min(s.receive_time for _, s in pending.values())
        poses = {body: pose for body, (pose, _) in pending.items()}
        return PoseFrame(self.frames, receive, poses, None, {body: s for body, (_, s) in pending.items()})

    def bodies(self) -> set[str]:
        self._drain()
        return set(self._seen)

    def fault_counts(self) -> dict[str, int]:
        """Dropped samples by cause since start (flat keys; running totals; never blocks)."""
        return {codec.cause_key(cause): n for cause, n in dict(self.dropped).items()}

    async def close(self) -> None:
        if not self._started:
            return
        self._started = False
        subscribers, self._subscribers = self._subscribers, []
        if self._batches is not None:
            subscribers.append(self._batches)
            self._batches = None
        pool = pool_of(self._shared)
        session, self._session = self._session, None
        if not pool.is_stuck(session):
            try:
                await bounded_call(
                    lambda: [_undeclare(s) for s in subscribers], CLOSE_UNDECLARE_TIMEOUT_S, "pose unsubscribe"
                )
            except CallTimedOut as exc:
                self.dropped["close_timed_out"] = self.dropped.get("close_timed_out", 0) + 1
                pool.mark_stuck(session)
                log.warning("zenoh pose source: %s", exc)
        self._pending = {}
        await pool.release(self.options)

    # -- the drain (the caller's thread; never blocks) ------------------------------------
    def _drain(self) -> None:
        """Take what waits in the ring (at most ``RING_CAPACITY`` samples, cheap key checks
        only), then decode newest first per body until one is valid (at most ``DECODE_MAX``
        decodes in all; batches within their own budget, see :meth:`_accept_batch`). Every
        sample arrived after the start of the last drain that emptied the ring
        (``_drained_at``) and before this one: its receive time is in between."""
        subscribers = self._subscribers
        if not subscribers:
            return
        started = self.clock.now()
        wall = time.time()
        since = self._drained_at
        waiting: dict[str, list[zenoh.Sample]] = {}
        batches: dict[str, list[zenoh.Sample]] = {}
        emptied = True
        try:
            for subscriber in subscribers:
                for _ in range(RING_CAPACITY):
                    sample = subscriber.try_recv()
                    if sample is None:
                        break
                    body = self._body_of(sample)
                    if body is not None:
                        waiting.setdefault(body, []).append(sample)
                else:
                    emptied = False
            if self._batches is not None:
                emptied = self._take_batches(batches) and emptied
        except zenoh.ZError:  # the session is closing
            return
        budget = [BATCH_BYTES_MAX, BATCH_ENTRIES_MAX]
        for samples in batches.values():
            for sample in reversed(samples):
                if self._accept_batch(sample, arrival_time(sample, started, wall, since), budget):
                    break
        budget = DECODE_MAX
        for body, samples in waiting.items():
            for sample in reversed(samples):
                if budget == 0:
                    self._drop("backlog", self.selector)
                    return
                budget -= 1
                if self._accept(body, sample, arrival_time(sample, started, wall, since)):
                    break
        if emptied:
            self._drained_at = started
        else:
            self._drop("backlog", self.selector)

    def _take_batches(self, batches: dict[str, list[zenoh.Sample]]) -> bool:
        """Move the waiting batches into ``batches`` by sender; False if the ring was full."""
        for _ in range(BATCH_RING_CAPACITY):
            sample = self._batches.try_recv()
            if sample is None:
                return True
            if sample.kind != zenoh.SampleKind.PUT:
                continue
            key = str(sample.key_expr)
            sender = key[len(self._batch_prefix):] if key.startswith(self._batch_prefix) else ""
            if not sender or "/" in sender:
                self._drop("pose batch key is not labctl/<lab>/poses/<sender>", key)
                continue
            batches.setdefault(sender, []).append(sample)
        return False

    def _accept_batch(self, sample: zenoh.Sample, arrived: float, budget: list[int]) -> bool:
        """Decode one batch into the pending frame, each body as :meth:`_accept` takes a single
        sample, charging ``budget`` ([bytes, entries] left in this drain) before each step;
        False (counted) when the batch as a whole is invalid. True, unread, when it does not fit
        the budget (counted): its sender's older batches are not looked at either."""
        key = str(sample.key_expr)
        size = len(sample.payload)
        try:
            if size > codec.MAX_BATCH_BYTES:
                raise codec.PayloadError("oversized")
            if size > budget[0]:
                raise codec.PayloadError(OVER_BUDGET)
            budget[0] -= size
            bodies = codec.parse_pose_batch(sample.payload.to_bytes())
            if len(bodies) > budget[1]:
                raise codec.PayloadError(OVER_BUDGET)
            budget[1] -= len(bodies)
        except codec.PayloadError as exc:
            self._drop(exc.cause, key)
            return exc.cause == OVER_BUDGET
        entries, bad = codec.pose_batch_entries(bodies, lambda body: self._body_allowed(body, key))
        for cause in bad:
            self._drop(cause, key)
        for body, decoded in entries:
            self._take(body, decoded, arrived)
        return True

    def _drop(self, cause: str, key: str) -> None:
        count = self.dropped.get(cause, 0) + 1
        self.dropped[cause] = count
        if count == 1:
            log.warning("zenoh pose source: dropped a sample on %s (%s); counting further ones", key, cause)

    def _body_of(self, sample: zenoh.Sample) -> str | None:
        """The sample's body, or None (counted) for a key or body this source does not take."""
        if sample.kind != zenoh.SampleKind.PUT:
            return None
        key = str(sample.key_expr)
        if self._ros2_bodies is not None:
            body = self._ros2_bodies.get(key, "")
        else:
            body = key[len(self._prefix) :] if key.startswith(self._prefix) else ""
        if not body or "/" in body:
            self._drop("pose key is not labctl/<lab>/pose/<body>", key)
            return None
        return body if self._body_allowed(body, key) else None

    def _body_allowed(self, body: str, key: str) -> bool:
        """Whether this source takes ``body`` (counted when not: unknown, or one too many)."""
        if self.expected_bodies is not None and body not in self.expected_bodies:
            self._drop("unknown body", key)
            return False
        if body not in self._seen and len(self._seen) >= MAX_BODIES:
            self._drop("too many bodies", key)
            return False
        return True

    def _accept(self, body: str, sample: zenoh.Sample, arrived: float) -> bool:
        """Decode one body's sample into the pending frame; False (counted) when it is invalid."""
        try:
            codec.check_size(len(sample.payload))
            payload = sample.payload.to_bytes()
            decoded = codec.decode_pose(payload) if self._ros2_decode is None else self._ros2_sample(sample, payload)
        except codec.PayloadError as exc:
            self._drop(exc.cause, str(sample.key_expr))
            return False
        self._take(body, decoded, arrived)
        return True

    def _take(self, body: str, decoded: codec.PoseSample, arrived: float) -> None:
        self._pending[body] = (decoded.pose, BodyStamp(decoded.frame, decoded.capture_time, arrived))
        if body not in self._seen:
            self._seen.add(body)
        self.capture_times[body] = decoded.capture_time
        self.received += 1

    def _ros2_sample(self, sample: zenoh.Sample, payload: bytes) -> codec.PoseSample:
        """A ROS 2 pose message as a pose sample (raises codec.PayloadError)."""
        pose = self._ros2_decode(payload)
        raw = sample.attachment
        attachment = ros2.decode_attachment(raw.to_bytes()) if raw is not None else None
        counter = attachment.sequence_number if attachment is not None else pose.stamp_ns
        return codec.PoseSample(counter, pose.stamp, Pose(pose.x, pose.y, pose.yaw))


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError:
        pass
