"""The host's side of one protocol session (``PROTOCOL.md``, "Sessions and freshness"): pure.

A :class:`HostSession` lives for one connection of :class:`~labctl.drivers.bluetooth.link.BluetoothLink`:
it picks nothing itself (the link passes the random epoch), numbers the frames, builds their
bytes, and judges each STATUS: one from another session, one older than the newest seen, or
one acknowledging a frame never sent is refused with a cause. From accepted STATUS frames it
keeps the challenge for the next RESUME, the round trip, the loss, and the **ack lag**: how
long the oldest frame the robot had not yet received when it sent the STATUS had been
waiting (the far end has stopped reading when that grows). Times are host monotonic seconds.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.session import FreshnessClock
from labctl.errors import LabctlError

RING = 1024  # send times kept for round-trip and ack-lag matching, by sequence number
MASK = 0xFFFFFFFF

#: Why the host refuses a valid STATUS frame from its robot.
STATUS_CAUSES = ("foreign_session", "stale_status", "future_ack")


def wire_time_us(now: float) -> int:
    """The host's sender time for monotonic ``now`` [s]: µs modulo 2³² (PROTOCOL.md)."""
    return round(now * 1e6) & MASK


class NoSession(LabctlError):
    """A COMMAND cannot go out: the robot has not yet answered this session (no challenge)."""


class StatusResult(NamedTuple):
    cause: str  # "" when accepted, else one of STATUS_CAUSES
    ack_lag_s: float  # see HostSession.on_status (0.0 when everything sent was acknowledged)


class HostSession:
    """One session: ``epoch`` (a random nonzero u32 chosen by the link), frames numbered from
    ``first_seq`` (u32, continuing across sessions). ``counts``: the link's running totals, to
    which the session adds ``frames_lost``, ``resume_refused`` and the STATUS_CAUSES."""

    def __init__(self, robot_id: int, epoch: int, first_seq: int, counts: dict[str, int]) -> None:
        self.robot_id = robot_id
        self.counts = counts
        self.epoch = epoch
        self.first_seq = first_seq & MASK
        self.seq = self.first_seq  # the next sequence to send
        self._sent_seq = [-1] * RING
        self._sent_at = [0.0] * RING
        self.need_resume = True  # the robot is latched (it is after our first STOP)
        self.challenge: int | None = None  # from the newest accepted STATUS
        self.resume_seq: int | None = None  # our newest RESUME
        self.status: codec.Status | None = None
        self.last_status_at: float | None = None
        self.max_ack: int | None = None
        self.last_status_seq = 0
        self.rtt: float | None = None
        self.rtt_max = 0.0
        self._baseline: tuple[int, int] | None = None  # (seq_ack, rx_count) of the previous STATUS
        self._status_clock = FreshnessClock()  # robot STATUS time → host time, quickest seen

    # -- frames out -----------------------------------------------------------------------
    @property
    def sent_any(self) -> bool:
        return self.seq != self.first_seq

    @property
    def last_seq(self) -> int:
        return (self.seq - 1) & MASK

    def _next_seq(self, now: float) -> int:
        seq = self.seq
        self.seq = (seq + 1) & MASK
        i = seq % RING
        self._sent_seq[i] = seq
        self._sent_at[i] = now
        return seq

    def stop(self, now: float) -> bytes:
        """A STOP (the robot latches; the next command needs a RESUME)."""
        self.need_resume = True
        return codec.make_stop(self.robot_id, self._next_seq(now), wire_time_us(now), self.epoch)

    def heartbeat(self, now: float) -> bytes:
        return codec.make_heartbeat(self.robot_id, self._next_seq(now), wire_time_us(now), self.epoch)

    def command(self, now: float, left: float, right: float) -> tuple[bytes, int]:
        """The bytes of one COMMAND (after a RESUME when the robot is latched) and the number of
        frames in them. NoSession when a RESUME is needed and no challenge is known;
        codec.ProtocolError when the speeds do not fit."""
        if not (math.isfinite(left) and math.isfinite(right)):
            raise codec.ProtocolError(f"non-finite wheel speeds ({left}, {right})")
        codec.make_command(self.robot_id, 0, 0, self.epoch, left, right)  # refuse before numbering
        resume = b""
        if self.need_resume:
            if self.challenge is None:
                raise NoSession("the robot has not answered this session yet")
            self.resume_seq = self._next_seq(now)
            resume = codec.make_resume(self.robot_id, self.resume_seq, wire_time_us(now), self.epoch, self.challenge)
            self.need_resume = False
        data = codec.make_command(self.robot_id, self._next_seq(now), wire_time_us(now), self.epoch, left, right)
        return resume + data, 2 if resume else 1

    # -- STATUS in ------------------------------------------------------------------------
    def on_status(self, frame: codec.Frame, status: codec.Status, now: float) -> StatusResult:
        """Judge a STATUS from our robot received at ``now``.

        Accepted only when it belongs to this session, acknowledges a frame we sent, and is newer
        than every STATUS accepted so far (a newer acknowledgement, or the same one with a newer
        STATUS sequence): a replayed STATUS is refused. ``ack_lag_s``: the STATUS's send time
        (estimated on the host clock from the quickest STATUS seen) minus the send time of the
        oldest frame it does not acknowledge; infinite when that frame is no longer remembered.
        """
        if frame.epoch != self.epoch:
            return self._refuse("foreign_session")
        ack = status.seq_ack
        if not self.sent_any or ((ack - self.first_seq) & MASK) > ((self.last_seq - self.first_seq) & MASK):
            return self._refuse("future_ack")
        if self.max_ack is not None and not (
            codec.seq_newer(ack, self.max_ack) or (ack == self.max_ack and codec.seq_newer(frame.seq, self.last_status_seq))
        ):
            return self._refuse("stale_status")
        self.max_ack, self.last_status_seq = ack, frame.seq
        self.status, self.last_status_at, self.challenge = status, now, status.challenge
        lateness = self._status_clock.observe(frame.time_us, wire_time_us(now)) * 1e-6
        i = ack % RING
        if self._sent_seq[i] == ack:
            rtt = now - self._sent_at[i] - status.ack_age_us * 1e-6
            if rtt >= 0.0:
                self.rtt = rtt
                self.rtt_max = max(self.rtt_max, rtt)
        if self._baseline is not None:
            d_seq = (ack - self._baseline[0]) & MASK
            d_rx = (status.rx_count - self._baseline[1]) & 0xFFFF
            if d_seq < 0x10000 and d_rx <= d_seq:
                self.counts["frames_lost"] += d_seq - d_rx
        self._baseline = (ack, status.rx_count)
        if (
            status.flags & codec.FLAG_LATCHED_STOP
            and not self.need_resume
            and self.resume_seq is not None
            and not codec.seq_newer(self.resume_seq, ack)
        ):
            self.need_resume = True  # our RESUME was refused (or a STOP came since): resume again
            self.counts["resume_refused"] += 1
        return StatusResult("", self._ack_lag(ack, now - lateness))

    def _refuse(self, cause: str) -> StatusResult:
        self.counts[cause] += 1
        return StatusResult(cause, 0.0)

    def _ack_lag(self, ack: int, status_sent_at: float) -> float:
        if ack == self.last_seq:
            return 0.0
        oldest = (ack + 1) & MASK
        i = oldest % RING
        if self._sent_seq[i] != oldest:
            return math.inf
        return max(0.0, status_sent_at - self._sent_at[i])
