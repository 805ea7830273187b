"""The robot's rules for accepting host frames (``PROTOCOL.md``, "Sessions and freshness"): pure.

:class:`RobotSession` decides, for each valid frame a robot receives, what the robot does
(drive, stop, resume, answer with a STATUS) or why it drops the frame (a cause of
:data:`ROBOT_CAUSES`). It owns the session epoch, the challenge a RESUME must echo, the
sequence window and the freshness clock. No I/O, no randomness of its own: the caller passes
a fresh random u32 with each frame, used when the rules pick a new challenge. The C twin is
``lp_session_*`` in ``c/labctl_proto.c``; tests check the two decision for decision.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import NamedTuple

from labctl.drivers.bluetooth import codec
from labctl.drivers.bluetooth.codec import FrameType

WATCHDOG_US = round(codec.WATCHDOG_S * 1e6)
LEAK_CAP_US = 1_000_000  # the freshness clock's drift allowance grows by at most this span per frame
LEAK_SHIFT = 10  # drift allowance: 1/1024 of the robot time between frames (~1000 ppm)

#: Why a robot drops a valid frame, in the order the rules check them (same order as lp_rcause).
ROBOT_CAUSES = ("robot_id", "unexpected", "epoch", "stale", "late", "challenge", "latched", "rejected")


class Action(IntEnum):
    """What the robot does with a frame (same values as C ``lp_action``)."""

    DROP = 0  # nothing; ``cause`` says why
    DRIVE = 1  # set the wheel speeds to the COMMAND's
    STOP = 2  # motors off, latched (also for a STOP that starts a new session)
    RESUME = 3  # latch cleared; answer with a STATUS (it carries the new challenge)
    STATUS = 4  # answer with a STATUS (a HEARTBEAT, or a STOP that started a session)
    REJECT = 5  # a COMMAND out of range: motors off, flag REJECTED (cause "rejected")


class Decision(NamedTuple):
    action: Action
    cause: str = ""
    answer: bool = False  # send a STATUS at once


def _s32(x: int) -> int:
    x &= 0xFFFFFFFF
    return x - 0x100000000 if x & 0x80000000 else x


class FreshnessClock:
    """One-way delay of host frames relative to the quickest seen in this session [µs].

    ``offset = rx − host_time`` (mod 2³²) is the clock difference plus the transit delay; the
    smallest offset seen stands for the path's base delay, so ``offset − min`` is how late a
    frame is. The minimum creeps up by 1/1024 of the robot time between frames (capped) so a
    robot clock running fast by up to ~1000 ppm is not taken for a growing delay.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.have = False
        self.offset_min = 0
        self.last_rx_us = 0

    def observe(self, host_time_us: int, rx_us: int) -> int:
        """The frame's lateness [µs] (0 for the quickest yet); updates the minimum."""
        offset = (rx_us - host_time_us) & 0xFFFFFFFF
        if not self.have:
            self.have, self.offset_min, self.last_rx_us = True, offset, rx_us
            return 0
        elapsed = (rx_us - self.last_rx_us) & 0xFFFFFFFF
        self.last_rx_us = rx_us
        if elapsed < 0x80000000:
            self.offset_min = (self.offset_min + (min(elapsed, LEAK_CAP_US) >> LEAK_SHIFT)) & 0xFFFFFFFF
        late = _s32(offset - self.offset_min)
        if late < 0:
            self.offset_min = offset
            return 0
        return late


class RobotSession:
    """The robot's protocol state: boots latched, with no session (epoch 0).

    robot_id: the id this robot answers to; wheel_limit: |wheel speed| above which a COMMAND
    is rejected [rad/s]; challenge: the first challenge (a random u32).
    """

    def __init__(self, robot_id: int, wheel_limit: float, challenge: int) -> None:
        self.robot_id = robot_id
        self.wheel_limit = wheel_limit
        self.epoch = 0
        self.challenge = challenge & 0xFFFFFFFF
        self.latched = True
        self.window = 0  # sequence of the newest host frame accepted in this session
        self.seq_ack = 0
        self.rx_count = 0
        self.clock = FreshnessClock()
        self.dropped = dict.fromkeys(ROBOT_CAUSES, 0)
        self.target = (0.0, 0.0)  # the last applied COMMAND's (left, right) [rad/s]

    def _drop(self, cause: str) -> Decision:
        self.dropped[cause] += 1
        return Decision(Action.DROP, cause)

    def _accept(self, frame: codec.Frame, rx_us: int) -> int:
        """Take the frame into the window (acknowledged); returns its lateness [µs]."""
        self.window = self.seq_ack = frame.seq
        self.rx_count = (self.rx_count + 1) & 0xFFFF
        return self.clock.observe(frame.time_us, rx_us)

    def handle(self, frame: codec.Frame, rx_us: int, random_u32: int) -> Decision:
        """Decide on one valid frame received at robot time ``rx_us`` [µs mod 2³²]."""
        t = frame.type
        if frame.robot_id != self.robot_id:
            if frame.robot_id == codec.BROADCAST_ID and t == FrameType.STOP:
                self.latched = True
                self.target = (0.0, 0.0)
                return Decision(Action.STOP)
            return self._drop("robot_id")
        if t == FrameType.STATUS:
            return self._drop("unexpected")
        if t == FrameType.STOP:
            self.latched = True
            self.target = (0.0, 0.0)
            if frame.epoch != 0 and frame.epoch != self.epoch:  # a new session
                self.epoch = frame.epoch
                self.challenge = random_u32 & 0xFFFFFFFF
                self.clock.reset()
                self._accept(frame, rx_us)
                return Decision(Action.STOP, answer=True)
            if frame.epoch == self.epoch != 0 and codec.seq_newer(frame.seq, self.window):
                self._accept(frame, rx_us)
            return Decision(Action.STOP)
        if self.epoch == 0 or frame.epoch != self.epoch:
            return self._drop("epoch")
        if not codec.seq_newer(frame.seq, self.window):
            return self._drop("stale")
        late = self._accept(frame, rx_us)
        if t == FrameType.HEARTBEAT:
            return Decision(Action.STATUS, answer=True)
        if late > WATCHDOG_US:
            return self._drop("late")
        if t == FrameType.RESUME:
            if codec.parse_resume(frame) != self.challenge:
                self.dropped["challenge"] += 1
                return Decision(Action.DROP, "challenge", answer=True)
            self.latched = False
            self.challenge = random_u32 & 0xFFFFFFFF  # a RESUME is good once
            return Decision(Action.RESUME, answer=True)
        if self.latched:
            return self._drop("latched")
        left, right = codec.parse_command(frame)
        limit = self.wheel_limit
        if not (math.isfinite(left) and math.isfinite(right) and abs(left) <= limit and abs(right) <= limit):
            self.dropped["rejected"] += 1
            self.target = (0.0, 0.0)
            return Decision(Action.REJECT, "rejected")
        self.target = (left, right)
        return Decision(Action.DRIVE)
