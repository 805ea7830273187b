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
