"""Profile sections for safety, drivers and agents, and the wording of validation errors.

Part of :mod:`labctl.profile` (which re-exports every model); SI units throughout.
"""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from labctl.profile_types import (
    MAX_DURATION_S, MAX_ROBOTS, BodyName, DriverName, Point, RobotName, StrictModel as _Model, bounded, positive,
)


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
    wheel_accel_max [rad/s²]; min_distance_m between robot centres; stop_on_out_of_view with
    out_of_view_margin_rad: a follower whose leader is past |α| = π/2 + margin [rad] is stopped
    (labctl.core.kinematics.leader_in_view); resume: 'auto' (after resume_hold_s all clear) or
    'manual' (every stop latches until cleared).
    """

    stale_pose_s: positive(10.0) = 0.05
    max_body_speed_mps: positive(100.0) = 3.0
    max_body_turn_rate_rad_s: positive(1e4) = 30.0
    wheel_accel_max: positive(1e6) = 400.0
    geofence: Optional[GeofenceSpec] = GeofenceSpec()
    min_distance_m: bounded(0.0, 100.0) = 0.1
    stop_on_out_of_view: bool = True
    out_of_view_margin_rad: bounded(0.0, 1.0) = 0.25
    resume: Literal["auto", "manual"] = "auto"
    resume_hold_s: bounded(0.0, MAX_DURATION_S) = 0.2


class CertificateSpec(_Model):
    """Limits of the loop certificate (labctl.stability): every robot's channel must have a closed-loop
    spectral radius <= max_spectral_radius [-] and at least these gain [dB], phase [deg] and delay
    [ticks] margins, or ``sim``, ``run`` and ``agent`` refuse the profile (``--allow-uncertified``)."""

    max_spectral_radius: bounded(0.0, 1.0, low_open=True) = 0.9995
    min_gain_margin_db: bounded(0.0, 60.0) = 6.0
    min_phase_margin_deg: bounded(0.0, 90.0) = 30.0
    min_delay_margin_ticks: bounded(0.0, 1000.0) = 1.0


class DriverSection(BaseModel):
    """One driver's section: ``driver`` names it (entry point); the other fields are its options,
    validated by the driver's own model when the run is assembled."""

    model_config = ConfigDict(extra="allow", frozen=True)
    driver: DriverName


class LinkSection(DriverSection):
    """A robot link: ``robot`` names the robot it drives."""

    robot: RobotName


class DriversSpec(_Model):
    """Which pose source and robot links a run uses (default: the simulated lab).

    ``bodies`` maps robot names to motion-capture body names where they differ;
    ``preflight_timeout_s`` bounds the wait for every body and link before anything moves.
    """

    pose_source: DriverSection = DriverSection(driver="sim")
    default_link: DriverSection = DriverSection(driver="sim")
    links: list[LinkSection] = Field(default=[], max_length=MAX_ROBOTS)
    bodies: dict[RobotName, BodyName] = Field(default={}, max_length=MAX_ROBOTS)
    preflight_timeout_s: positive(MAX_DURATION_S) = 5.0


class AgentsSpec(_Model):
    """Decentralised runs: robots whose controller runs in ``labctl agent`` (one process each).

    bus / supervisor_bus: the agents' and the supervisor's Zenoh session settings (mode,
    listen, connect, multicast_scouting, gossip_scouting, lab — drivers/zenoh_bus/options.py;
    typically the supervisor a router that listens, agents clients that connect); drivers:
    the pose source and links agents use (default: the profile's ``drivers``); lab: the
    ``<lab>`` key chunk;
    access_control: Zenoh authentication and access control for the lab's keys
    (docs/zenoh-access-control.md); leader_timeout_s: a follower's agent stops its robot when its leader's agent has been
    silent this long [s] or its liveliness token is gone; supervisor_timeout_s: an agent whose
    supervisor has answered none of its control queries (one each 0.5 s) for this long [s] after
    the start stops its robots and ends its run (exit 4; restarted, it rejoins the experiment);
    a partition that heals sooner only stops the robots (stale poses) until it heals, so make it
    longer than the partitions the formation should ride out; wait_for_start: agents hold their
    robots until the supervisor starts the experiment; future_tolerance_s: messages stamped
    further ahead than this [s] of the receiver's clock are dropped.
    """

    robots: list[RobotName] = Field(default=[], max_length=MAX_ROBOTS)
    lab: DriverName = "lab"
    bus: dict[str, object] = {}
    supervisor_bus: dict[str, object] = {}
    drivers: Optional[DriversSpec] = None
    leader_timeout_s: positive(60.0) = 0.1
    supervisor_timeout_s: positive(3600.0) = 30.0
    wait_for_start: bool = True
    future_tolerance_s: positive(60.0) = 0.5
    access_control: Optional[dict[str, object]] = None

    @field_validator("bus", "supervisor_bus")
    @classmethod
    def _bus(cls, v: dict, info: ValidationInfo) -> dict:
        from labctl.drivers.zenoh_bus.options import ZenohSessionOptions

        try:
            ZenohSessionOptions.model_validate({"lab": info.data.get("lab", "lab"), **v})
        except ValidationError as exc:
            raise ValueError("; ".join(describe_error(e) for e in exc.errors())) from None
        return v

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


def describe_error(error: dict, model: type | None = None) -> str:
    """One pydantic error as ``field = value: what was expected`` (value errors carry their own wording);
    an unknown key of ``model`` gets the closest known one ("did you mean")."""
    loc = ".".join(str(p) for p in error["loc"]) or "profile"
    msg = error["msg"].removeprefix("Value error, ")
    if model is not None and error["type"] == "extra_forbidden" and error["loc"]:
        from labctl.suggest import did_you_mean, fields_at

        msg += did_you_mean(str(error["loc"][-1]), fields_at(model, error["loc"]))
    if error["type"] in ("value_error", "assertion_error"):
        return msg if loc == "profile" else f"{loc}: {msg}"
    value = error.get("input")
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return f"{loc} = {shown}: {msg}"
