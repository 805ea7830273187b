"""Replay pose source: a recorded session's pose frames, re-played in real time as if from the mocap.

Use it to exercise links and dashboards without robots moving in closed loop: the frames are
the recorded ones, whatever the robots do now. Frame k of the recording is due when the
clock has advanced (k_rec · h) / speed since ``start``; ``latest()`` returns the newest due
frame, re-stamped with the current clock time as its receive time (capture times and frame
numbers are kept, so the safety checks see a monotonic stream).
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
        self._next = i + 1
        f = self._frames[i]
        capture = None if f.capture_time is None else f.capture_time + self._t0
        return PoseFrame(f.frame_number + self._offset_frames, self.clock.now(), f.poses, capture)

    def bodies(self) -> set[str]:
        return set(self._seen)

    async def close(self) -> None:
        self._frames.clear()


POSE_SOURCE = DriverPlugin(
    ReplaySourceOptions,
    lambda options, context, robot=None: ReplayPoseSource(options, context.clock),
    "pose frames of a recorded session, re-played in real time",
)
