"""Simulated lab drivers: the plant simulator as a pose source and as robot links.

Both talk to one :class:`labctl.sim.world.SimWorld` per run (``DriverContext.shared``).
The world advances with the tick index (``on_tick``), so ``labctl run`` on the simulated
lab behaves like the real lab in real time and is bit-identical to ``labctl sim`` on a
virtual clock.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict

from labctl.runtime.ports import LinkHealth, PoseFrame, RobotCommand
from labctl.runtime.registry import DriverContext, DriverPlugin
from labctl.sim.world import SimWorld


class SimSourceOptions(BaseModel):
    """The simulated motion capture: the plant's noisy poses, one frame per tick."""

    model_config = ConfigDict(extra="forbid")
    driver: Literal["sim"] = "sim"


class SimLinkOptions(BaseModel):
    """A simulated robot link: commands go to the plant with the profile's command delay."""

    model_config = ConfigDict(extra="forbid")
    driver: Literal["sim"] = "sim"


def shared_world(context: DriverContext) -> SimWorld:
    """The run's simulated world, created on first use."""
    world = context.shared.get("sim_world")
    if world is None:
        world = context.shared["sim_world"] = SimWorld(context.profile)
    return world


class SimPoseSource:
    """Pose frames from the simulated world, advanced to tick k by ``on_tick(k)``.

    The simulated mocap captures when the tick asks, so a frame's capture time is its
    receive time on the daemon's clock (``capture_on_daemon_clock``): a late tick does not
    make a simulated pose look old. ``fault_counts``: ``superseded`` (frames replaced before
    the daemon read them)."""

    name = "sim"

    def __init__(self, world: SimWorld, clock) -> None:
        self.world = world
        self.clock = clock
        self._frame: PoseFrame | None = None
        self._seen: set[str] = set()
        self.superseded = 0

    async def start(self) -> None:
        self._seen = set(self.world.plant.names)

    def on_tick(self, k: int) -> None:
        if self._frame is not None:
            self.superseded += 1
        now = self.clock.now()
        self._frame = self.world.frame(k, now)._replace(capture_time=now, capture_on_daemon_clock=True)

    def fault_counts(self) -> dict[str, int]:
        return {"superseded": self.superseded}

    def latest(self) -> PoseFrame | None:
        frame, self._frame = self._frame, None
        return frame

    def bodies(self) -> set[str]:
        return set(self._seen)

    async def close(self) -> None:
        self._frame = None


class SimLink:
    """A robot in the simulated world; always healthy while open. ``fault_counts``:
    ``dropped_closed`` (commands sent while the link was not open)."""

    def __init__(self, world: SimWorld, robot: str) -> None:
        self.world = world
        self.robot = robot
        self._open = False
        self.sent = 0
        self.dropped_closed = 0

    async def open(self) -> None:
        self._open = True

    def send(self, command: RobotCommand) -> None:
        if self._open:
            self.world.apply({self.robot: (command.v, command.omega)})
            self.sent += 1
        else:
            self.dropped_closed += 1

    def fault_counts(self) -> dict[str, int]:
        return {"dropped_closed": self.dropped_closed}

    def stop(self, command: RobotCommand) -> None:
        self.world.apply({self.robot: (0.0, 0.0)})
        self.sent += 1

    def health(self) -> LinkHealth:
        return LinkHealth(self._open, "simulated" if self._open else "closed", 0.0, self.sent, 0)

    async def close(self) -> None:
        self.world.apply({self.robot: (0.0, 0.0)})
        self._open = False


POSE_SOURCE = DriverPlugin(
    SimSourceOptions,
    lambda options, context, robot=None: SimPoseSource(shared_world(context), context.clock),
    "plant simulator poses (VICON-like noise)",
)
ROBOT_LINK = DriverPlugin(
    SimLinkOptions,
    lambda options, context, robot: SimLink(shared_world(context), robot),
    "robot in the plant simulator",
)
