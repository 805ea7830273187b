"""Profiles: what robots, who follows whom, references, controller and gains, plant, metrics.

A profile is a YAML file validated once at load by these pydantic models; every error
names the field, the value and what was expected (:class:`labctl.errors.ProfileError`).
Units: SI throughout — metres, seconds, radians (``*_deg`` fields are degrees, as named).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from labctl.core.control import WheelGeometry
from labctl.core.formation import FormationGraph
from labctl.core.kinematics import Pose
from labctl.core.references import Circle, FormationSchedule, Lemniscate, Polyline, Trajectory
from labctl.errors import ConfigurationError, ProfileError

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositivePair = tuple[PositiveFloat, PositiveFloat]
Point = tuple[FiniteFloat, FiniteFloat]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CircleSpec(_Model):
    """Circle χ*(t) of ``radius`` [m] about ``center`` [m], one lap per ``period_s``."""

    kind: Literal["circle"] = "circle"
    center: Point = (0.0, 0.0)
    radius: PositiveFloat = 0.5
    period_s: PositiveFloat = 30.0
    phase_rad: FiniteFloat = 0.0
    clockwise: bool = False

    def build(self) -> Trajectory:
        return Circle(self.center, self.radius, self.period_s, self.phase_rad, self.clockwise)


class LemniscateSpec(_Model):
    """Figure-eight of half-width ``size`` [m], one loop per ``period_s``."""

    kind: Literal["lemniscate"] = "lemniscate"
    center: Point = (0.0, 0.0)
    size: PositiveFloat = 0.5
    period_s: PositiveFloat = 40.0

    def build(self) -> Trajectory:
        return Lemniscate(self.center, self.size, self.period_s)


class PolylineSpec(_Model):
    """Constant ``speed_mps`` along straight segments through ``waypoints`` [m]."""

    kind: Literal["polyline"] = "polyline"
    waypoints: list[Point] = Field(min_length=2)
    speed_mps: PositiveFloat = 0.1
    loop: bool = False

    def build(self) -> Trajectory:
        return Polyline(self.waypoints, self.speed_mps, self.loop)


TrajectorySpec = Annotated[Union[CircleSpec, LemniscateSpec, PolylineSpec], Field(discriminator="kind")]


class FormationSegment(_Model):
    """From ``from_s`` [s] on, hold distance ``d`` [m] and formation angle ``alpha`` [rad] (eq. 3)."""

    from_s: NonNegativeFloat = 0.0
    d: PositiveFloat
    alpha: FiniteFloat


class AdrcGains(_Model):
    """Observer (ζ, ω [rad/s]) per channel (eqs. 13, 23) and control W̄ [rad/s]^½ (eqs. 16, 27)."""

    zeta: PositivePair
    omega: PositivePair
    wbar: PositivePair = (1.2, 1.2)
    extended_states: int = Field(default=1, ge=1, le=4)


class PiGains(_Model):
    """PI baseline: W̄ per channel; K_P = 2 W_PI, K_I = W_PI², W_PI = W̄²/2 (section 4.1)."""

    wbar: PositivePair = (1.2, 1.2)


class RobotGeometrySpec(_Model):
    """Front point l [m], wheel radius [m], wheel base [m], wheel speed limit [rad/s]."""

    front_point_l: PositiveFloat = 0.1
    wheel_radius: PositiveFloat = 0.045
    wheel_base: PositiveFloat = 0.25
    wheel_speed_max: PositiveFloat = 30.0

    def wheels(self) -> WheelGeometry:
        return WheelGeometry(self.wheel_radius, self.wheel_base, self.wheel_speed_max)


class RobotSpec(_Model):
    """One robot. The leader has a ``trajectory``; a follower ``follows`` another robot with a ``formation``.

    ``initial_pose`` [x m, y m, θ rad] for the simulator; by default the leader starts on
    its reference heading along it and each follower at its first formation set-point.
    """

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")
    follows: Optional[str] = None
    trajectory: Optional[TrajectorySpec] = None
    formation: Optional[list[FormationSegment]] = None
    initial_pose: Optional[tuple[FiniteFloat, FiniteFloat, FiniteFloat]] = None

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

    longitudinal: NonNegativeFloat = 0.0
    lateral: FiniteFloat = 0.0
    variation: NonNegativeFloat = 0.0
    period_s: PositiveFloat = 6.0


class SlopeSpec(_Model):
    """A sloped rectangle of the floor [m]: robots in it drift downhill at drift_gain·sin(angle) [m/s]."""

    x: Point
    y: Point
    angle_deg: Annotated[float, Field(gt=0.0, lt=45.0)] = 10.0
    downhill_deg: FiniteFloat = 0.0
    drift_gain_mps: PositiveFloat = 0.25
    edge_m: NonNegativeFloat = 0.05

    @model_validator(mode="after")
    def _ordered(self) -> "SlopeSpec":
        if self.x[0] >= self.x[1] or self.y[0] >= self.y[1]:
            raise ValueError(f"slope rectangle needs x=[min, max], y=[min, max] with min < max, got x={self.x}, y={self.y}")
        return self


class PlantSpec(_Model):
    """Simulated plant (eq. 1 with slip, slopes, noise, motor lag, command delay)."""

    substeps: int = Field(default=2, ge=1, le=100)
    motor_time_constant_s: NonNegativeFloat = 0.02
    command_delay_ticks: int = Field(default=0, ge=0, le=200)
    position_noise_m: NonNegativeFloat = 0.0005
    heading_noise_rad: NonNegativeFloat = 0.002
    slip: SlipSpec = SlipSpec()
    slopes: list[SlopeSpec] = []


class MetricsSpec(_Model):
    """Metric windows [[t0, t1] s] and settling bands (position and distance [m], angle [rad])."""

    windows_s: list[tuple[NonNegativeFloat, NonNegativeFloat]] = [(0.0, 30.0), (5.0, 15.0), (20.0, 30.0)]
    position_band_m: PositiveFloat = 0.01
    distance_band_m: PositiveFloat = 0.01
    angle_band_rad: PositiveFloat = 0.05


class GeofenceSpec(_Model):
    """The arena rectangle [m]; a robot outside it is stopped (latched)."""

    x: Point = (-2.5, 2.5)
    y: Point = (-2.0, 2.0)

    @model_validator(mode="after")
    def _ordered(self) -> "GeofenceSpec":
        if self.x[0] >= self.x[1] or self.y[0] >= self.y[1]:
            raise ValueError(f"geofence needs x=[min, max], y=[min, max] with min < max, got x={self.x}, y={self.y}")
        return self


class SafetySpec(_Model):
    """Safety supervisor limits (labctl.runtime.safety). SI units.

    stale_pose_s: a body without a fresh frame for this long stops its robot and its followers;
    max_body_speed_mps / max_body_turn_rate_rad_s: faster apparent motion is a rejected jump;
    wheel_accel_max [rad/s²]; min_distance_m between robot centres; resume: 'auto' (after
    resume_hold_s all clear) or 'manual' (every stop latches until cleared).
    """

    stale_pose_s: PositiveFloat = 0.05
    max_body_speed_mps: PositiveFloat = 3.0
    max_body_turn_rate_rad_s: PositiveFloat = 30.0
    wheel_accel_max: PositiveFloat = 400.0
    geofence: Optional[GeofenceSpec] = GeofenceSpec()
    min_distance_m: NonNegativeFloat = 0.1
    stop_on_out_of_view: bool = True
    resume: Literal["auto", "manual"] = "auto"
    resume_hold_s: NonNegativeFloat = 0.2


class DriverSection(BaseModel):
    """One driver's section: ``driver`` names it (entry point); the other fields are its options,
    validated by the driver's own model when the run is assembled."""

    model_config = ConfigDict(extra="allow", frozen=True)
    driver: str = Field(min_length=1)


class LinkSection(DriverSection):
    """A robot link: ``robot`` names the robot it drives."""

    robot: str


class DriversSpec(_Model):
    """Which pose source and robot links a run uses (default: the simulated lab).

    ``bodies`` maps robot names to motion-capture body names where they differ;
    ``preflight_timeout_s`` bounds the wait for every body and link before anything moves.
    """

    pose_source: DriverSection = DriverSection(driver="sim")
    default_link: DriverSection = DriverSection(driver="sim")
    links: list[LinkSection] = []
    bodies: dict[str, str] = {}
    preflight_timeout_s: PositiveFloat = 5.0


class AgentsSpec(_Model):
    """Decentralised runs: robots whose controller runs in ``labctl agent`` (one process each).

    bus / supervisor_bus: the agents' and the supervisor's Zenoh session settings (mode,
    listen, connect, multicast_scouting, gossip_scouting, lab — drivers/zenoh_bus/options.py;
    typically the supervisor a router that listens, agents clients that connect); drivers:
    the pose source and links agents use (default: the profile's ``drivers``); lab: the
    ``<lab>`` key chunk;
    access_control: Zenoh authentication and access control for the lab's keys
    (docs/zenoh-access-control.md); leader_timeout_s: a follower's agent stops its robot when its leader's agent has been
    silent this long [s] or its liveliness token is gone; wait_for_start: agents hold their
    robots until the supervisor starts the experiment; future_tolerance_s: messages stamped
    further ahead than this [s] of the receiver's clock are dropped.
    """

    robots: list[str] = []
    lab: str = "lab"
    bus: dict[str, object] = {}
    supervisor_bus: dict[str, object] = {}
    drivers: Optional[DriversSpec] = None
    leader_timeout_s: PositiveFloat = 0.1
    wait_for_start: bool = True
    future_tolerance_s: PositiveFloat = 0.5
    access_control: Optional[dict[str, object]] = None

    @field_validator("access_control")
    @classmethod
    def _access(cls, v: Optional[dict]) -> Optional[dict]:
        if v is not None:
            from labctl.agents.access import parse_access_control

            try:
                parse_access_control(v, "agents.access_control")
            except ValueError as exc:
                raise ValueError(str(exc)) from None
        return v


class Profile(_Model):
    """A whole experiment. ``controller`` picks the ADRC (paper) or the PI baseline for every robot."""

    name: str = Field(min_length=1)
    description: str = ""
    tick_s: PositiveFloat = 0.005
    duration_s: PositiveFloat = 30.0
    seed: int = 0
    controller: Literal["adrc", "pi"] = "adrc"
    geometry: RobotGeometrySpec = RobotGeometrySpec()
    leader_gains: AdrcGains = AdrcGains(zeta=(7.0, 7.0), omega=(40.0, 40.0))
    follower_gains: AdrcGains = AdrcGains(zeta=(4.0, 4.0), omega=(30.0, 30.0))
    pi_gains: PiGains = PiGains()
    singular_margin: PositiveFloat = 0.05
    robots: list[RobotSpec] = Field(min_length=1)
    plant: PlantSpec = PlantSpec()
    safety: SafetySpec = SafetySpec()
    drivers: DriversSpec = DriversSpec()
    agents: AgentsSpec = AgentsSpec()
    metrics: MetricsSpec = MetricsSpec()

    @field_validator("tick_s")
    @classmethod
    def _tick(cls, v: float) -> float:
        if v > 0.1:
            raise ValueError(f"tick_s = {v} s is longer than 0.1 s; expected a control tick like 0.005")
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


def _describe(error: dict) -> str:
    loc = ".".join(str(p) for p in error["loc"]) or "profile"
    msg = error["msg"].removeprefix("Value error, ")
    if error["type"] in ("value_error", "assertion_error"):
        return msg if loc == "profile" else f"{loc}: {msg}"
    value = error.get("input")
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return f"{loc} = {shown}: {msg}"


def parse_profile(data: object, source: str = "<profile>") -> Profile:
    """Validate a profile mapping; raises ProfileError listing every problem."""
    if not isinstance(data, dict):
        raise ProfileError(f"{source}: expected a mapping of profile fields at the top level, got {type(data).__name__}")
    try:
        return Profile.model_validate(data)
    except ValidationError as exc:
        lines = [_describe(e) for e in exc.errors()]
        raise ProfileError(f"{source}: invalid profile\n  " + "\n  ".join(lines)) from None


def load_profile(path: str | Path) -> Profile:
    """Read and validate a YAML profile file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such profile file") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read profile ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ProfileError(f"{path}: not valid YAML: {exc}") from None
    return parse_profile(data, str(path))
