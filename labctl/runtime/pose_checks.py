"""Per-body pose acceptance: which samples of a pose frame the safety supervisor believes.

Pure: no clock, no I/O; every time comes in as an argument [s].

A *sample* is one body's pose in one frame with its stamps: counter n, capture time c on the
sender's clock [s] (None: unknown) and receive time r on the daemon's clock [s]. A frame's
``frame_number`` / ``capture_time`` / ``receive_time`` stamp all its bodies, unless
``PoseFrame.stamps`` gives a body its own (bodies sent by different senders).

Checks, in order; the first that fails rejects the sample and is counted as
``<body>.<cause>`` (``unknown_body`` for bodies of no robot):

* ``non_finite`` — x, y or θ is NaN or infinite;
* ``counter_not_advancing`` — n is not above the counter of the body's last good sample;
  except ``counter_reset``: a sample with a capture time that advanced and is fresh (see
  *Age*) comes from a restarted sender — counted, and the body starts its resume streak
  from it (see *Resume*), so it is used only after ``resume_samples`` good samples;
* ``capture_not_advancing`` — c is not after the last good sample's capture time;
* ``capture_ahead`` — since the last good sample, c advanced more than r did, by more than
  ``stale_pose_s`` (a capture clock does not run ahead of real time);
* ``too_old`` — the sample was older than ``stale_pose_s`` when it arrived (see *Age*);
* ``pose_jump`` — it moved faster than ``max_body_speed_mps`` or turned faster than
  ``max_body_turn_rate_rad_s`` since the previous good sample of the track, over
  dt = the difference of capture times (receive times without them), at least one tick h.

*Age.* Capture times are on the sender's clock, whose offset to the daemon's clock is
unknown. Per body the gate keeps the offsets o = r − c [s] of good samples and their minimum
o_min over the last ``offset_window_s`` of receive time (4 buckets; the newest bucket is
kept however old, so a stale period does not erase the reference). o_min is the offset of
the quickest delivery seen, so a sample arrives o − o_min [s] old and was captured at
m = c + o_min = r − (o − o_min) on the daemon's clock. A sample with o − o_min >
``stale_pose_s`` is ``too_old``; an accepted pose is fresh at tick time t while
t − m ≤ ``stale_pose_s``. The window lets o_min follow slow drift between the clocks
(100 ppm is 0.5 ms over 5 s); o_min rises at most ``MAX_OFFSET_RISE`` = 5·10⁻⁴ s per second
of receive time, so a delay line that lengthens its delay step by step gains at most
0.5 ms/s (a sender's clock drifts less than 10⁻⁴ s/s). A sample without a capture time has c = r (o = 0: the
daemon's receive time is all there is); a frame with ``capture_on_daemon_clock`` has
o_min = 0, so its age is exactly r − c.

*Resume.* A body seen for the first time is accepted at once (start-up). A body whose track
has gone stale (no fresh pose at t) resumes only after ``resume_samples`` consecutive good
samples, each jump-checked against the previous one of the streak — never against the last
pose before the stale period, which after a long enough gap would let any old track pass.
Counters and capture times must still advance past the last good sample, so a replayed
old track never comes back. Any rejected sample restarts the streak.

A flood of implausible samples therefore keeps a body stale: its robot stops (safe), and
every sample is counted by cause.
"""

from __future__ import annotations

import math
from typing import Iterable, Mapping

from labctl.core.kinematics import TWO_PI, Pose
from labctl.runtime.ports import PoseFrame

NON_FINITE = "non_finite"
COUNTER_NOT_ADVANCING = "counter_not_advancing"
CAPTURE_NOT_ADVANCING = "capture_not_advancing"
CAPTURE_AHEAD = "capture_ahead"
TOO_OLD = "too_old"
POSE_JUMP = "pose_jump"
UNKNOWN_BODY = "unknown_body"
COUNTER_RESET = "counter_reset"
CAUSES = (NON_FINITE, COUNTER_NOT_ADVANCING, COUNTER_RESET, CAPTURE_NOT_ADVANCING, CAPTURE_AHEAD, TOO_OLD, POSE_JUMP)

_BUCKETS = 4
MAX_OFFSET_RISE = 5e-4
"""Fastest rise of the offset minimum o_min [s per s of receive time]."""


class BodyTrack:
    """One body's accepted pose and what the checks remember about its samples.

    pose / mapped: the last accepted pose and its capture time on the daemon clock [s];
    counter / capture / receive: stamps of the last good sample; prev_pose: its pose, the jump
    reference; streak: good samples since the track went stale (recovering).
    """

    __slots__ = (
        "bucket_start",
        "buckets",
        "capture",
        "counter",
        "mapped",
        "o_min",
        "o_min_at",
        "pose",
        "prev_pose",
        "receive",
        "recovering",
        "streak",
    )

    def __init__(self) -> None:
        self.pose: Pose | None = None
        self.mapped = -math.inf
        self.counter: int | None = None
        self.capture = -math.inf
        self.receive = -math.inf
        self.prev_pose: Pose | None = None
        self.recovering = False
        self.streak = 0
        self.bucket_start = -math.inf
        self.buckets: list[float] = []
        self.o_min = math.inf
        self.o_min_at = -math.inf

    def note_offset(self, o: float, r: float, window_s: float) -> None:
        """Add the offset o = r − c [s] of a good sample received at r [s] to the minimum filter."""
        span = window_s / _BUCKETS
        buckets = self.buckets
        if buckets and r - self.bucket_start < span:
            if o < buckets[-1]:
                buckets[-1] = o
                if o < self.o_min:
                    self.o_min = o
                    self.o_min_at = r
            return
        buckets.append(o)
        self.bucket_start = r
        if len(buckets) > _BUCKETS:
            del buckets[0]
            lowest = min(buckets)
            if lowest > self.o_min:
                lowest = min(lowest, self.o_min + MAX_OFFSET_RISE * (r - self.o_min_at))
            self.o_min = lowest
            self.o_min_at = r
        elif o < self.o_min:
            self.o_min = o
            self.o_min_at = r


class PoseGate:
    """Checks samples per body (see the module docstring) and keeps every body's track."""

    def __init__(
        self,
        known: Iterable[str],
        h: float,
        stale_pose_s: float,
        max_body_speed_mps: float,
        max_body_turn_rate_rad_s: float,
        resume_samples: int = 3,
        offset_window_s: float = 5.0,
    ) -> None:
        self.known = frozenset(known)
        self.h = h
        self.stale = stale_pose_s
        self.v_max = max_body_speed_mps
        self.w_max = max_body_turn_rate_rad_s
        self.resume_samples = max(int(resume_samples), 1)
        self.window = offset_window_s
        self.tracks: dict[str, BodyTrack] = {}
        self.counts: dict[str, int] = {}
        self.first_seen: list[tuple[str | None, str]] = []
        """(body, key) of every rejection key counted for the first time (drained by the supervisor)."""

    def _reject(self, body: str | None, cause: str) -> None:
        key = cause if body is None else f"{body}.{cause}"
        counts = self.counts
        n = counts.get(key, 0) + 1
        counts[key] = n
        if n == 1:
            self.first_seen.append((body, key))

    def ingest(self, frame: PoseFrame | None, now: float) -> dict[str, Pose]:
        """Check the frame's samples; return every body's pose that is fresh at ``now`` [s]."""
        tracks = self.tracks
        stale = self.stale
        if frame is not None:
            n0, r0, poses, c0, stamps, on_daemon_clock = frame  # PoseFrame's fields, in their order
            known = self.known
            isfinite = math.isfinite
            has_capture0 = c0 is not None
            if not has_capture0:
                c0 = r0
            n, c, r, has_capture = n0, c0, r0, has_capture0  # the frame's stamps, unless a body has its own
            h, v_max, w_max = self.h, self.v_max, self.w_max
            window = self.window
            span = window / _BUCKETS
            stale_after = stale + 1e-12  # a track older than this at ``now`` [s] is stale
            pi, hypot = math.pi, math.hypot
            for body, pose in poses.items():
                if body not in known:
                    self._reject(None, UNKNOWN_BODY)
                    continue
                x, y, theta = pose
                if not (isfinite(x) and isfinite(y) and isfinite(theta)):
                    self._reject(body, NON_FINITE)
                    continue
                if stamps is not None:
                    stamp = stamps.get(body)
                    if stamp is None:
                        n, c, r, has_capture = n0, c0, r0, has_capture0
                    else:
                        n, c, r = stamp
                        has_capture = c is not None
                        if not has_capture:
                            c = r
                try:
                    tr = tracks[body]
                except KeyError:
                    tr = tracks[body] = BodyTrack()
                last_capture = tr.capture
                if tr.counter is not None:
                    if n <= tr.counter:
                        if not (has_capture and c > last_capture and r - c - (0.0 if on_daemon_clock else tr.o_min) <= stale):
                            self._reject(body, COUNTER_NOT_ADVANCING)
                            tr.streak = 0
                            continue
                        self._reject(body, COUNTER_RESET)  # a restarted sender: resume from scratch
                        tr.recovering = True
                        tr.streak = 0
                    if has_capture and c <= last_capture:
                        self._reject(body, CAPTURE_NOT_ADVANCING)
                        tr.streak = 0
                        continue
                    if (c - last_capture) - (r - tr.receive) > stale:
                        self._reject(body, CAPTURE_AHEAD)
                        tr.streak = 0
                        continue
                o = r - c
                o_min = 0.0 if on_daemon_clock else (tr.o_min if tr.o_min <= o else o)
                if o - o_min > stale:
                    self._reject(body, TOO_OLD)
                    tr.streak = 0
                    continue
                recovering = tr.recovering
                if not recovering and tr.pose is not None and now - tr.mapped > stale_after:
                    recovering = tr.recovering = True  # stale: the old track is no jump reference
                    tr.streak = 0
                prev = None if recovering and tr.streak == 0 else tr.prev_pose
                if prev is not None:
                    dt = c - last_capture
                    if dt < h:
                        dt = h
                    x_prev, y_prev, theta_prev = prev
                    turn = (theta - theta_prev + pi) % TWO_PI - pi
                    if hypot(x - x_prev, y - y_prev) > v_max * dt or abs(turn) > w_max * dt:
                        self._reject(body, POSE_JUMP)
                        tr.streak = 0
                        continue
                if type(pose) is not Pose:
                    pose = Pose(float(x), float(y), float(theta))
                tr.counter = n
                tr.capture = c
                tr.receive = r
                tr.prev_pose = pose
                if not on_daemon_clock:
                    buckets = tr.buckets
                    if not buckets or r - tr.bucket_start >= span or o < buckets[-1]:
                        tr.note_offset(o, r, window)
                if recovering:
                    tr.streak += 1
                    if tr.streak < self.resume_samples:
                        continue
                    tr.recovering = False
                    tr.streak = 0
                tr.pose, tr.mapped = pose, c + o_min
        horizon = now - stale - 1e-12
        fresh: dict[str, Pose] = {}
        for name, tr in tracks.items():
            if tr.mapped >= horizon and not tr.recovering:
                fresh[name] = tr.pose  # type: ignore[assignment]
        return fresh

    def rejections_by_body(self) -> dict[str, dict[str, int]]:
        """Rejection counts per body, then per cause (unknown bodies under ``None``'s key '')."""
        out: dict[str, dict[str, int]] = {}
        for key, n in self.counts.items():
            body, _, cause = key.rpartition(".")
            out.setdefault(body, {})[cause] = n
        return out


def pose_ages(tracks: Mapping[str, BodyTrack], now: float) -> dict[str, float]:
    """Age [s] at ``now`` of every body's accepted pose (for status lines and tests)."""
    return {name: now - tr.mapped for name, tr in tracks.items() if tr.pose is not None}
