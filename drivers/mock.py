"""Mock drivers for tests and dry runs: scripted poses and recording links, with faults.

They stand at the hardware boundary only; everything above them is the real daemon.

* :class:`ScriptedPoseSource` — frames from a function of the tick index, with dropped
  frames, frames delayed by whole ticks, NaN poses and backwards timestamps on chosen ticks
  (``fault_counts``: ``dropped`` scripted drops, ``superseded`` frames replaced unread).
* :class:`RecordingLink` — keeps every command it was given (``commands``, ``stops``), and
  can go unhealthy from a chosen tick or refuse to open.
"""

from __future__ import annotations

import collections
from typing import Callable, Literal, Mapping, Optional

from pydantic import BaseModel, ConfigDict

from labctl.core.kinematics import Pose
from labctl.runtime.ports import DriverError, LinkHealth, PoseFrame, RobotCommand
from labctl.runtime.registry import DriverContext, DriverPlugin

PoseScript = Callable[[int], Mapping[str, Pose]]


class ScriptedPoseSource:
    """Frames ``script(k)`` at tick k, stamped with the clock; faults chosen per tick index."""

    name = "mock"

    def __init__(
        self,
        script: PoseScript,
        clock,
        drop_ticks: set[int] | Callable[[int], bool] = frozenset(),
        delay_ticks: int = 0,
        nan_ticks: Mapping[int, str] | None = None,
        backwards_ticks: set[int] = frozenset(),
    ) -> None:
        self.script = script
        self.clock = clock
        self.drop = drop_ticks if callable(drop_ticks) else (lambda k, s=frozenset(drop_ticks): k in s)
        self.delay_ticks = delay_ticks
        self.nan_ticks = dict(nan_ticks or {})
        self.backwards_ticks = set(backwards_ticks)
        self._pipeline: collections.deque[PoseFrame] = collections.deque()
        self._latest: PoseFrame | None = None
        self._seen: set[str] = set()
        self.frames_made = 0
        self.dropped = 0
        self.superseded = 0

    async def start(self) -> None:
        self._seen = set(self.script(0))

    def _frame(self, k: int) -> PoseFrame:
        poses = dict(self.script(k))
        body = self.nan_ticks.get(k)
        if body is not None:
            poses[body] = Pose(float("nan"), 0.0, 0.0)
        number = k - 10 if k in self.backwards_ticks else k
        self.frames_made += 1
        now = self.clock.now()
        return PoseFrame(number, now, poses, capture_time=now if k not in self.backwards_ticks else now - 1.0)

    def on_tick(self, k: int) -> None:
        if not self.drop(k):
            self._pipeline.append(self._frame(k))
        else:
            self.dropped += 1
        while len(self._pipeline) > self.delay_ticks:
            frame = self._pipeline.popleft()
            if self._latest is not None:
                self.superseded += 1
            self._latest = frame
            self._seen.update(frame.poses)

    def latest(self) -> PoseFrame | None:
        frame, self._latest = self._latest, None
        return frame

    def bodies(self) -> set[str]:
        return set(self._seen)

    def fault_counts(self) -> dict[str, int]:
        return {"dropped": self.dropped, "superseded": self.superseded}

    async def close(self) -> None:
        self._pipeline.clear()


class RecordingLink:
    """Remembers every command; ``fail_from_tick`` makes it report down from that tick on."""

    def __init__(
        self,
        robot: str,
        fail_from_tick: int | None = None,
        recover_at_tick: int | None = None,
        open_error: str | None = None,
    ) -> None:
        self.robot = robot
        self.fail_from_tick = fail_from_tick
        self.recover_at_tick = recover_at_tick
        self.open_error = open_error
        self.commands: list[RobotCommand] = []
        self.stops: list[RobotCommand] = []
        self.closed_with_stop = False
        self.is_open = False
        self._tick = 0

    async def open(self) -> None:
        if self.open_error:
            raise DriverError(f"link to {self.robot}: {self.open_error}")
        self.is_open = True

    def on_tick(self, k: int) -> None:
        self._tick = k

    def _down(self) -> bool:
        if self.fail_from_tick is None or self._tick < self.fail_from_tick:
            return False
        return self.recover_at_tick is None or self._tick < self.recover_at_tick

    def send(self, command: RobotCommand) -> None:
        self.commands.append(command)

    def stop(self, command: RobotCommand) -> None:
        self.commands.append(command)
        self.stops.append(command)

    def health(self) -> LinkHealth:
        up = self.is_open and not self._down()
        return LinkHealth(up, "mock" if up else "mock link down", 0.0, len(self.commands), 0)

    async def close(self) -> None:
        self.closed_with_stop = True
        self.stops.append(RobotCommand(self._tick, 0.0, 0.0, 0.0, 0.0, 0.0, stop=True))
        self.is_open = False


class MockSourceOptions(BaseModel):
    """Static poses per body [x m, y m, θ rad], for dry runs of links and dashboards."""

    model_config = ConfigDict(extra="forbid")
    driver: Literal["mock"] = "mock"
    poses: dict[str, tuple[float, float, float]] = {}


class MockLinkOptions(BaseModel):
    """A link that records commands; optionally down from a tick on."""

    model_config = ConfigDict(extra="forbid")
    driver: Literal["mock"] = "mock"
    fail_from_tick: Optional[int] = None


def _static_source(options: MockSourceOptions, context: DriverContext, robot=None) -> ScriptedPoseSource:
    poses = {name: Pose(*p) for name, p in options.poses.items()}
    if not poses:
        poses = dict(context.profile.initial_poses())
    return ScriptedPoseSource(lambda k: poses, context.clock)


POSE_SOURCE = DriverPlugin(MockSourceOptions, _static_source, "static scripted poses (tests, dry runs)")
ROBOT_LINK = DriverPlugin(
    MockLinkOptions,
    lambda options, context, robot: RecordingLink(robot, options.fail_from_tick),
    "recording link (tests)",
)
