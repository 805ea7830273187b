"""Replay pose source: a recorded session's pose frames, re-played in real time as if from the mocap.

Use it to exercise links and dashboards without robots moving in closed loop: the frames are
the recorded ones, whatever the robots do now. Frame k of the recording is due when the
clock has advanced (k_rec · h) / speed since ``start``; ``latest()`` returns the newest due
frame, re-stamped on the daemon's clock: receive time = now, capture time = its due time
(``capture_on_daemon_clock``, so its age is how late it was picked up, at any speed), frame
numbers kept (plus the frames of earlier loops), per-body stamps of the recording dropped
(their sender clocks belong to the recorded run). ``fault_counts``: ``skipped_behind``
(due frames passed over because a newer one was due too).
"""

from __future__ import annotations

import bisect
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from labctl.runtime.ports import DriverError, PoseFrame
from labctl.runtime.registry import DriverPlugin


class ReplaySourceOptions(BaseModel):
    """session: folder of a recorded session; speed: 1 = as recorded; loop: start again at the end."""

    model_config = ConfigDict(extra="forbid")
    driver: Literal["replay"] = "replay"
    session: Path
    speed: float = Field(default=1.0, gt=0.0)
    loop: bool = False


class ReplayPoseSource:
    """Frames of a recorded session on the daemon's clock."""

    name = "replay"

    def __init__(self, options: ReplaySourceOptions, clock) -> None:
        self.options = options
        self.clock = clock
        self._frames: list[PoseFrame] = []
        self._due: list[float] = []
        self._t0 = 0.0
        self._next = 0
        self._offset_frames = 0
        self._seen: set[str] = set()
        self.skipped_behind = 0

    async def start(self) -> None:
        from labctl.session.reader import read_session
        from labctl.errors import LabctlError

        try:
            session = read_session(self.options.session)
        except LabctlError as exc:
            raise DriverError(f"replay source: {exc}") from None
        h = session.profile.tick_s
        for rec in session.ticks:
            frame = session.frame(rec["tick"])
            if frame is not None:
                self._frames.append(frame)
                self._due.append(rec["tick"] * h / self.options.speed)
                self._seen.update(frame.poses)
        if not self._frames:
            raise DriverError(f"replay source: session {self.options.session} has no pose frames")
        self._t0 = self.clock.now()

    def latest(self) -> PoseFrame | None:
        elapsed = self.clock.now() - self._t0
        if self.options.loop and self._next >= len(self._frames):
            span = self._due[-1] + 1e-9
            self._t0 += span
            elapsed -= span
            self._offset_frames += self._frames[-1].frame_number + 1
            self._next = 0
        i = bisect.bisect_right(self._due, elapsed) - 1
        if i < self._next:
            return None
        self.skipped_behind += i - self._next
        self._next = i + 1
        f = self._frames[i]
        due = self._t0 + self._due[i]
        return PoseFrame(f.frame_number + self._offset_frames, self.clock.now(), f.poses, due, None, True)

    def fault_counts(self) -> dict[str, int]:
        return {"skipped_behind": self.skipped_behind}

    def bodies(self) -> set[str]:
        return set(self._seen)

    async def close(self) -> None:
        self._frames.clear()


POSE_SOURCE = DriverPlugin(
    ReplaySourceOptions,
    lambda options, context, robot=None: ReplayPoseSource(options, context.clock),
    "pose frames of a recorded session, re-played in real time",
)
