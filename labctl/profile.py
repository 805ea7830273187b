"""Profiles: what robots, who follows whom, references, controller and gains, plant, metrics.

A profile is a YAML file validated once at load by these pydantic models; every error
names the field, the value and what was expected (:class:`labctl.errors.ProfileError`).
Units: SI throughout — metres, seconds, radians (``*_deg`` fields are degrees, as named).
Hostile files are refused before parsing (:mod:`labctl.profile_loading`: size, encoding, depth,
aliases, duplicate keys); every number has a stated range and every name is a safe file name
(:mod:`labctl.profile_types`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

from pydantic import Field, ValidationError, field_validator, model_validator

from labctl.core.control import WheelGeometry
from labctl.core.formation import FormationGraph
from labctl.core.kinematics import Pose
from labctl.core.references import Circle, FormationSchedule, Lemniscate, Polyline, Trajectory
from labctl.errors import ConfigurationError, ProfileError
from labctl.profile_loading import load_yaml_text, read_profile_text
from labctl.profile_sections import (  # GeofenceSpec, LinkSection: re-exported with the other sections
    AgentsSpec, CertificateSpec, DriverSection, DriversSpec, GeofenceSpec, LinkSection, SafetySpec, describe_error,
)
from labctl.profile_types import (
    MAX_DURATION_S, MAX_ROBOT_TICKS, MAX_ROBOTS, MIN_TICK_S, Angle, Bandwidth, Coordinate, Fraction, Gain, Period,
    Point, ProfileName, RobotName, Seed, StrictModel as _Model, Text, bounded, positive,
)

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Seconds = positive(MAX_DURATION_S)
GainPair = tuple[Gain, Gain]


class CircleSpec(_Model):
    """Circle χ*(t) of ``radius`` [m] about ``center`` [m], one lap per ``period_s``."""

    kind: Literal["circle"] = "circle"
    center: Point = (0.0, 0.0)
    radius: positive(1000.0) = 0.5
    period_s: Period = 30.0
    phase_rad: Angle = 0.0
    clockwise: bool = False

    def build(self) -> Trajectory:
        return Circle(self.center, self.radius, self.period_s, self.phase_rad, self.clockwise)


class LemniscateSpec(_Model):
    """Figure-eight of half-width ``size`` [m], one loop per ``period_s``."""

    kind: Literal["lemniscate"] = "lemniscate"
    center: Point = (0.0, 0.0)
    size: positive(1000.0) = 0.5
    period_s: Period = 40.0

    def build(self) -> Trajectory:
        return Lemniscate(self.center, self.size, self.period_s)


class PolylineSpec(_Model):
    """Constant ``speed_mps`` along straight segments through ``waypoints`` [m]."""

    kind: Literal["polyline"] = "polyline"
    waypoints: list[Point] = Field(min_length=2, max_length=1000)
    speed_mps: positive(10.0) = 0.1
    loop: bool = False

    def build(self) -> Trajectory:
        return Polyline(self.waypoints, self.speed_mps, self.loop)


TrajectorySpec = Annotated[Union[CircleSpec, LemniscateSpec, PolylineSpec], Field(discriminator="kind")]


class FormationSegment(_Model):
    """From ``from_s`` [s] on, hold distance ``d`` [m] and formation angle ``alpha`` [rad] (eq. 3)."""

    from_s: bounded(0.0, MAX_DURATION_S) = 0.0
    d: positive(100.0)
    alpha: Angle


class AdrcGains(_Model):
    """Observer (ζ, ω [rad/s]) per channel (eqs. 13, 23) and control W̄ [rad/s]^½ (eqs. 16, 27).

    saturation_aware: hold the disturbance estimates ẑ while the applied command differs from
    the computed one (wheel saturation, safety limits) — conditional integration; off in the paper.
    """

    zeta: GainPair
    omega: tuple[Bandwidth, Bandwidth]
    wbar: GainPair = (1.2, 1.2)
    extended_states: int = Field(default=1, ge=1, le=4)
    saturation_aware: bool = False


class PiGains(_Model):
    """PI baseline: W̄ per channel; K_P = 2 W_PI, K_I = W_PI², W_PI = W̄²/2 (section 4.1)."""

    wbar: GainPair = (1.2, 1.2)


class RobotGeometrySpec(_Model):
    """Front point l [m], wheel radius [m], wheel base [m], wheel speed limit [rad/s]."""

    front_point_l: positive(1.0) = 0.1
    wheel_radius: positive(1.0) = 0.045
    wheel_base: positive(10.0) = 0.25
    wheel_speed_max: positive(1000.0) = 30.0

    def wheels(self) -> WheelGeometry:
        return WheelGeometry(self.wheel_radius, self.wheel_base, self.wheel_speed_max)


class RobotSpec(_Model):
    """One robot. The leader has a ``trajectory``; a follower ``follows`` another robot with a ``formation``.

    ``initial_pose`` [x m, y m, θ rad] for the simulator; by default the leader starts on
    its reference heading along it and each follower at its first formation set-point.
    """

    name: RobotName
    follows: Optional[RobotName] = None
    trajectory: Optional[TrajectorySpec] = None
    formation: Optional[list[FormationSegment]] = Field(default=None, max_length=100)
    initial_pose: Optional[tuple[Coordinate, Coordinate, Angle]] = None

    @model_validator(mode="after")
    def _role(self) -> "RobotSpec":
        if self.follows is None and self.trajectory is None:
            raise ValueError(f"robot {self.name!r}: a leader needs a `trajectory` (or set `follows` to make it a follower)")
        if self.follows is not None and self.trajectory is not None:
            raise ValueError(f"robot {self.name!r}: a follower (follows={self.follows!r}) must not have a `trajectory`")
        if self.follows is not None and not self.formation:
            raise ValueError(f"robot {self.name!r}: a follower needs a `formation` schedule (list of d, alpha)")
        if self.follows is None and self.formation:
            raise ValueError(f"robot {self.name!r}: only followers take a `formation`")
        return self


class SlipSpec(_Model):
    """Wheel slip fractions of v [-] and their sinusoidal modulation (see labctl.sim.plant)."""

    longitudinal: Fraction = 0.0
    lateral: bounded(-1.0, 1.0) = 0.0
    variation: Fraction = 0.0
    period_s: Period = 6.0


class SlopeSpec(_Model):
    """A sloped rectangle of the floor [m]: robots in it drift downhill at drift_gain·sin(angle) [m/s]."""

    x: Point
    y: Point
    angle_deg: Annotated[float, Field(gt=0.0, lt=45.0)] = 10.0
    downhill_deg: bounded(-360.0, 360.0) = 0.0
    drift_gain_mps: positive(10.0) = 0.25
    edge_m: bounded(0.0, 10.0) = 0.05

    @model_validator(mode="after")
    def _ordered(self) -> "SlopeSpec":
        if self.x[0] >= self.x[1] or self.y[0] >= self.y[1]:
            raise ValueError(f"slope rectangle needs x=[min, max], y=[min, max] with min < max, got x={self.x}, y={self.y}")
        return self


class PlantSpec(_Model):
    """The plant model (eq. 1 with slip, slopes, noise, motor lag, command delay, wheel-speed scale).

    The simulator runs it; for a real lab it describes the real robots (measured, or written by
    ``labctl identify``). motor_time_constant_s [s]; command_delay_ticks [ticks] between a
    command and its wheels; wheel_speed_scale [-] real wheel speed per commanded wheel speed.
    """

    substeps: int = Field(default=2, ge=1, le=100)
    motor_time_constant_s: bounded(0.0, 10.0) = 0.02
    command_delay_ticks: int = Field(default=0, ge=0, le=200)
    wheel_speed_scale: Annotated[float, Field(gt=0.1, le=10.0)] = 1.0
    position_noise_m: bounded(0.0, 1.0) = 0.0005
    heading_noise_rad: bounded(0.0, math.pi) = 0.002
    slip: SlipSpec = SlipSpec()
    slopes: list[SlopeSpec] = Field(default=[], max_length=100)


class MetricsSpec(_Model):
    """Metric windows [[t0, t1] s] and settling bands (position and distance [m], angle [rad])."""

    windows_s: list[tuple[bounded(0.0, MAX_DURATION_S), bounded(0.0, MAX_DURATION_S)]] = Field(
        default=[(0.0, 30.0), (5.0, 15.0), (20.0, 30.0)], min_length=1, max_length=32
    )
    position_band_m: positive(100.0) = 0.01
    distance_band_m: positive(100.0) = 0.01
    angle_band_rad: positive(2 * math.pi) = 0.05

    @field_validator("windows_s")
    @classmethod
    def _ordered(cls, windows: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for i, (t0, t1) in enumerate(windows):
            if not t0 < t1:
                raise ValueError(f"window [{i}] = [{t0}, {t1}] s: expected [t0, t1] with t0 < t1")
        return windows


class Profile(_Model):
    """A whole experiment. ``controller`` picks the ADRC (paper) or the PI baseline for every robot."""

    name: ProfileName
    description: Text = ""
    tick_s: PositiveFloat = 0.005
    duration_s: Seconds = 30.0
    seed: Seed = 0
    controller: Literal["adrc", "pi"] = "adrc"
    geometry: RobotGeometrySpec = RobotGeometrySpec()
    leader_gains: AdrcGains = AdrcGains(zeta=(7.0, 7.0), omega=(40.0, 40.0))
    follower_gains: AdrcGains = AdrcGains(zeta=(4.0, 4.0), omega=(30.0, 30.0))
    pi_gains: PiGains = PiGains()
    singular_margin: positive(1.0) = 0.05
    robots: list[RobotSpec] = Field(min_length=1, max_length=MAX_ROBOTS)
    plant: PlantSpec = PlantSpec()
    safety: SafetySpec = SafetySpec()
    drivers: DriversSpec = DriversSpec()
    agents: AgentsSpec = AgentsSpec()
    metrics: MetricsSpec = MetricsSpec()
    certificate: CertificateSpec = CertificateSpec()
    insecure: bool = False
    """Accept listening beyond loopback without authentication (labctl.security): warned at every start, recorded."""

    @field_validator("tick_s")
    @classmethod
    def _tick(cls, v: float) -> float:
        if not MIN_TICK_S <= v <= 0.1:
            raise ValueError(f"tick_s = {v} s: expected a control tick in [{MIN_TICK_S}, 0.1] s, like 0.005")
        return v

    @model_validator(mode="after")
    def _formation(self) -> "Profile":
        names = [r.name for r in self.robots]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"robots: duplicate robot names {dupes}; expected each name once")
        try:
            FormationGraph({r.name: r.follows for r in self.robots})
        except ConfigurationError as exc:
            raise ValueError(f"robots: {exc}") from None
        self._check_size()
        self._check_drivers(names)
        self._check_limits()
        l = self.geometry.front_point_l
        for i, robot in enumerate(self.robots):
            for j, seg in enumerate(robot.formation or []):
                where = f"robots[{i}] ({robot.name}).formation[{j}].alpha"
                if math.cos(seg.alpha) < 0.0:
                    raise ValueError(
                        f"{where} = {seg.alpha} rad puts the leader outside the follower's field of view "
                        f"(set (7) of Proposition 1, where B_ij can be singular); expected |alpha| <= pi/2"
                    )
                if abs(l / seg.d + math.cos(seg.alpha)) < self.singular_margin:
                    raise ValueError(
                        f"{where} = {seg.alpha} rad with d = {seg.d} m is near-singular "
                        f"(|l/d + cos alpha| < {self.singular_margin}); expected a formation away from cos alpha = -l/d"
                    )
        return self

    def _check_size(self) -> None:
        ticks = self.duration_s / self.tick_s
        if ticks * len(self.robots) > MAX_ROBOT_TICKS:
            raise ValueError(
                f"duration_s = {self.duration_s} s at tick_s = {self.tick_s} s is {ticks:.0f} ticks x {len(self.robots)} "
                f"robots; expected at most {MAX_ROBOT_TICKS} robot-ticks (the run log's size)"
            )
        leader = next(i for i, r in enumerate(self.robots) if r.follows is None)
        try:
            self.robots[leader].trajectory.build()  # type: ignore[union-attr]
        except ConfigurationError as exc:
            raise ValueError(f"robots[{leader}] ({self.robots[leader].name}).trajectory: {exc}") from None

    def _check_drivers(self, names: list[str]) -> None:
        seen: set[str] = set()
        for i, link in enumerate(self.drivers.links):
            if link.robot not in names:
                raise ValueError(f"drivers.links[{i}].robot = {link.robot!r}: no such robot; expected one of {names}")
            if link.robot in seen:
                raise ValueError(f"drivers.links[{i}].robot = {link.robot!r}: robot has two links; expected one per robot")
            seen.add(link.robot)
        for i, robot in enumerate(self.agents.robots):
            if robot not in names:
                raise ValueError(f"agents.robots[{i}] = {robot!r}: no such robot; expected one of {names}")
        for robot, body in self.drivers.bodies.items():
            if robot not in names:
                raise ValueError(f"drivers.bodies.{robot} = {body!r}: no such robot; expected one of {names}")
        bodies = list(self.drivers.bodies.values())
        dupes = sorted({b for b in bodies if bodies.count(b) > 1})
        if dupes:
            raise ValueError(f"drivers.bodies: motion-capture bodies {dupes} are mapped to two robots")

    def _check_limits(self) -> None:
        s, g = self.safety, self.geometry
        if s.stale_pose_s < self.tick_s:
            raise ValueError(
                f"safety.stale_pose_s = {s.stale_pose_s} s is shorter than tick_s = {self.tick_s} s; "
                "every pose would be stale by the next tick"
            )
        top_speed = g.wheel_speed_max * g.wheel_radius
        if s.max_body_speed_mps < top_speed:
            raise ValueError(
                f"safety.max_body_speed_mps = {s.max_body_speed_mps} m/s is below the robots' top speed "
                f"{top_speed:.3f} m/s (wheel_speed_max x wheel_radius); real motion would be rejected as jumps"
            )
        for robot in self.robots:
            for j, seg in enumerate(robot.formation or []):
                if seg.d <= s.min_distance_m:
                    raise ValueError(
                        f"robots ({robot.name}).formation[{j}].d = {seg.d} m is not above safety.min_distance_m = "
                        f"{s.min_distance_m} m; the formation itself would trigger the minimum-distance stop"
                    )
        if s.geofence is not None:
            traj = next(r for r in self.robots if r.follows is None).trajectory.build()  # type: ignore[union-attr]
            (x0, x1), (y0, y1) = s.geofence.x, s.geofence.y
            n = max(int(self.duration_s / 0.1), 1)
            for i in range(n + 1):
                px, py = traj.point(i * self.duration_s / n)
                if not (x0 <= px <= x1 and y0 <= py <= y1):
                    raise ValueError(
                        f"the leader's trajectory leaves safety.geofence (x={s.geofence.x}, y={s.geofence.y}) at "
                        f"t = {i * self.duration_s / n:.1f} s, point ({px:.2f}, {py:.2f}) m"
                    )

    def body_of(self, robot: str) -> str:
        """The motion-capture body name of a robot."""
        return self.drivers.bodies.get(robot, robot)

    def link_section(self, robot: str) -> DriverSection:
        """The link driver section of a robot (its own or the default)."""
        return next((l for l in self.drivers.links if l.robot == robot), self.drivers.default_link)

    def robot(self, name: str) -> RobotSpec:
        return next(r for r in self.robots if r.name == name)

    def graph(self) -> FormationGraph:
        return FormationGraph({r.name: r.follows for r in self.robots})

    def trajectory(self) -> Trajectory:
        return self.robot(self.graph().root).trajectory.build()  # type: ignore[union-attr]

    def schedules(self) -> dict[str, FormationSchedule]:
        return {
            r.name: FormationSchedule([(s.from_s, s.d, s.alpha) for s in r.formation])
            for r in self.robots
            if r.formation
        }

    def n_ticks(self) -> int:
        return int(round(self.duration_s / self.tick_s))

    def initial_poses(self) -> dict[str, Pose]:
        """Explicit ``initial_pose`` or the default placement (on the reference, at the set-point)."""
        graph = self.graph()
        l = self.geometry.front_point_l
        traj = self.trajectory()
        poses: dict[str, Pose] = {}
        for name in graph.order:
            spec = self.robot(name)
            if spec.initial_pose is not None:
                poses[name] = Pose(*spec.initial_pose)
                continue
            if spec.follows is None:
                p0, p1 = traj.point(0.0), traj.point(self.tick_s)
                theta = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
                chi = p0
            else:
                lead = poses[spec.follows]
                theta = lead.theta
                seg = spec.formation[0]  # type: ignore[index]
                chi_lead = (lead.x + l * math.cos(theta), lead.y + l * math.sin(theta))
                chi = (
                    chi_lead[0] - seg.d * math.cos(theta - seg.alpha),
                    chi_lead[1] - seg.d * math.sin(theta - seg.alpha),
                )
            poses[name] = Pose(chi[0] - l * math.cos(theta), chi[1] - l * math.sin(theta), theta)
        return poses


MAX_LISTED_ERRORS = 20


def parse_profile(data: object, source: str = "<profile>") -> Profile:
    """Validate a profile mapping; raises ProfileError listing the problems (the first 20)."""
    if not isinstance(data, dict):
        raise ProfileError(f"{source}: expected a mapping of profile fields at the top level, got {type(data).__name__}")
    try:
        return Profile.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors()
        lines = [describe_error(e, Profile) for e in errors[:MAX_LISTED_ERRORS]]
        if len(errors) > MAX_LISTED_ERRORS:
            lines.append(f"... and {len(errors) - MAX_LISTED_ERRORS} more")
        raise ProfileError(f"{source}: invalid profile\n  " + "\n  ".join(lines)) from None


def load_profile(path: str | Path) -> Profile:
    """Read and validate a YAML profile file, under the limits of :mod:`labctl.profile_loading`."""
    return parse_profile(load_yaml_text(read_profile_text(path), str(path)), str(path))
