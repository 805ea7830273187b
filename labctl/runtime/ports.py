"""Ports: the two small contracts between the daemon and the hardware edges.

Adapters live in ``drivers/`` (installed as ``labctl.drivers``) and are found through the
entry-point groups ``labctl.pose_sources`` and ``labctl.robot_links`` (see
``labctl.runtime.registry``). The docstrings here are the specification an adapter meets.

Rules for every adapter:

* Nothing called from the tick blocks: ``latest()``, ``send()``, ``stop()`` and
  ``health()`` return at once (queue, write to a non-blocking transport, or drop).
* Library errors are translated at the boundary into :class:`labctl.errors.LabctlError`
  subclasses (``DriverError``); a lost link is reported through ``health()``, not raised
  from ``send()``.
* ``stop()`` always goes out when the transport is up (it bypasses any rate limiting and
  is repeated by the daemon every tick while a robot is stopped).
* Every rejection, drop and failure is counted by cause, never only logged: an adapter may
  offer ``fault_counts() -> Mapping[str, int]`` (cause → running total since open, never
  decreasing, non-blocking). The daemon totals them (see :func:`fault_counts_of`) into the
  end-of-run table, the session and Rerun.
"""

from __future__ import annotations

from typing import Mapping, NamedTuple, Protocol, runtime_checkable

from labctl.core.kinematics import Pose
from labctl.errors import LabctlError


class DriverError(LabctlError, RuntimeError):
    """A driver failed to open, or was configured with something that cannot work."""


class BodyStamp(NamedTuple):
    """One body's own stamps, for frames whose bodies come from different senders.

    counter: the sender's per-body counter (strictly increasing for a healthy sender);
    capture_time: on the sender's clock [s] (None if unknown); receive_time: on the daemon's
    clock [s].
    """

    counter: int
    capture_time: float | None
    receive_time: float


class PoseFrame(NamedTuple):
    """One motion-capture frame.

    frame_number: the source's counter (strictly increasing for a healthy source);
    capture_time: when the frame was captured, on the source's clock [s] (None if unknown);
    receive_time: when the host received it, on the daemon's clock [s];
    poses: body name → pose [m, m, rad; world frame]. An occluded body is simply absent.
    stamps: per body, the sender's own counter and times, when they differ per body (they
    then replace frame_number / capture_time / receive_time for that body's checks);
    capture_on_daemon_clock: True when capture times are read on the daemon's clock (their
    age is then ``now − capture_time`` exactly, with no offset estimate).
    """

    frame_number: int
    receive_time: float
    poses: Mapping[str, Pose]
    capture_time: float | None = None
    stamps: Mapping[str, BodyStamp] | None = None
    capture_on_daemon_clock: bool = False


class LinkHealth(NamedTuple):
    """A link's state: up, a human-readable detail, round-trip time [s] and counters."""

    up: bool
    detail: str = ""
    round_trip_s: float | None = None
    sent: int = 0
    lost: int = 0
    extra: Mapping[str, float] | None = None


@runtime_checkable
class PoseSource(Protocol):
    """A stream of pose frames.

    ``start`` connects (may await); afterwards frames arrive in the background and
    ``latest`` hands the daemon the newest frame received since its previous call (or None),
    without blocking. ``close`` releases everything (idempotent).
    """

    name: str

    async def start(self) -> None: ...

    def latest(self) -> PoseFrame | None: ...

    def bodies(self) -> set[str]:
        """Bodies seen so far (for the pre-flight check)."""
        ...

    async def close(self) -> None: ...


class RobotCommand(NamedTuple):
    """A command for one robot at tick ``tick``: body velocities and the matching wheel speeds.

    v [m/s], omega [rad/s]; wheel_right / wheel_left [rad/s] computed by the host with the
    profile's wheel radius and base; ``stop`` marks a stop command (all zeros).
    """

    tick: int
    time_s: float
    v: float
    omega: float
    wheel_right: float
    wheel_left: float
    stop: bool = False


@runtime_checkable
class RobotLink(Protocol):
    """The way to one robot.

    ``open`` connects (may await; raises DriverError when it cannot work at all, e.g. a
    port that does not exist). ``send`` queues one command without blocking; ``stop``
    queues a stop that always goes out; ``health`` reports without blocking; ``close``
    sends a final stop when possible and releases everything (idempotent).
    """

    robot: str

    async def open(self) -> None: ...

    def send(self, command: RobotCommand) -> None: ...

    def stop(self, command: RobotCommand) -> None: ...

    def health(self) -> LinkHealth: ...

    async def close(self) -> None: ...


def fault_counts_of(adapter: object) -> dict[str, int]:
    """An adapter's fault counters by cause (``{}`` when it has none or they cannot be read)."""
    counts = getattr(adapter, "fault_counts", None)
    if counts is None:
        return {}
    try:
        return {str(cause): int(n) for cause, n in counts().items()}
    except Exception:  # a broken adapter must not break the run's accounting
        return {"fault_counts_unreadable": 1}
