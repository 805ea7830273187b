"""``drivers.pose_source`` options of the motion-capture source, validated once at load.

The backend keys are those libmotioncapture 1.1 reads from its config dict, by system; they
are passed to it as strings (:meth:`MocapSourceOptions.backend_config`).
"""

from __future__ import annotations

from typing import Literal, Union

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, model_validator

System = Literal["vicon", "optitrack", "qualisys", "vrpn", "mock"]

#: Backend keys libmotioncapture 1.1 reads from its config dict, by system, with their type.
#: (``hostname`` has its own option; "enable_pointclout" is libmotioncapture's own spelling.)
BACKEND_KEYS: dict[str, dict[str, type]] = {
    "vicon": {"enable_objects": bool, "enable_pointclout": bool, "enable_pointcloud": bool},
    "optitrack": {"interface_ip": str, "port_command": int},
    "qualisys": {"port": int, "enable_objects": bool, "enable_pointcloud": bool, "enable_pointclout": bool},
    "vrpn": {},
    "mock": {"rigid_bodies": str, "pointcloud": str, "frequency": int},
}
#: We never use point clouds: ask the backends not to stream them (overridable in ``config``).
_DEFAULTS: dict[str, dict[str, str]] = {
    "vicon": {"enable_pointclout": "0", "enable_pointcloud": "0"},
    "qualisys": {"enable_pointclout": "0", "enable_pointcloud": "0"},
}

ConfigValue = Union[StrictBool, StrictInt, StrictFloat, str]
MockBody = tuple[float, float, float, float, float, float, float]


class MocapSourceOptions(BaseModel):
    """``drivers.pose_source`` for motion capture through libmotioncapture.

    system: which backend; hostname: the server ("host[:port]" for VICON, default port 801;
    ignored by mock); config: further backend keys (``BACKEND_KEYS``), passed as strings;
    mock_bodies: for ``system: mock``, static bodies name → (x, y, z [m], qw, qx, qy, qz),
    NaN for an occluded body; mock_frequency_hz: the mock's frame rate;
    up_axis / yaw_offset_rad / position_scale: see :mod:`labctl.drivers.mocap.geometry`;
    connect_timeout_s: a child that gives no frame this long after it started is restarted;
    frame_timeout_s: a child whose frames stop this long is restarted;
    restart_backoff_initial_s / _max_s: restart delay, doubling after each failed child,
    back to the initial one after a child that streamed for a second;
    terminate_timeout_s: SIGTERM → SIGKILL grace (at close cut to fit ``source.CLOSE_BUDGET_S``).
    """

    model_config = ConfigDict(extra="forbid")
    driver: Literal["mocap"] = "mocap"
    system: System
    hostname: str = "localhost"
    config: dict[str, ConfigValue] = {}
    mock_bodies: dict[str, MockBody] = {}
    mock_frequency_hz: int = Field(100, gt=0, le=10_000)
    up_axis: Literal["z", "y"] = "z"
    yaw_offset_rad: float = Field(0.0, allow_inf_nan=False)
    position_scale: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    connect_timeout_s: float = Field(10.0, gt=0.0, allow_inf_nan=False)
    frame_timeout_s: float = Field(0.5, gt=0.0, allow_inf_nan=False)
    restart_backoff_initial_s: float = Field(0.5, gt=0.0, allow_inf_nan=False)
    restart_backoff_max_s: float = Field(10.0, gt=0.0, allow_inf_nan=False)
    terminate_timeout_s: float = Field(0.5, gt=0.0, le=1.5, allow_inf_nan=False)

    @model_validator(mode="after")
    def _consistent(self) -> "MocapSourceOptions":
        if self.restart_backoff_max_s < self.restart_backoff_initial_s:
            raise ValueError(
                f"restart_backoff_max_s = {self.restart_backoff_max_s} must be >= "
                f"restart_backoff_initial_s = {self.restart_backoff_initial_s}"
            )
        if self.system != "mock" and not self.hostname.strip():
            raise ValueError(f"hostname must name the {self.system} server, got {self.hostname!r}")
        known = BACKEND_KEYS[self.system]
        for key, value in self.config.items():
            if key == "hostname":
                raise ValueError("config.hostname: use the hostname option instead")
            if key not in known:
                listed = ", ".join(sorted(known)) or "none"
                raise ValueError(
                    f"config.{key} = {value!r} is not read by the {self.system} backend; known keys: {listed}"
                )
            _check_value(f"config.{key}", value, known[key])
        if self.system != "mock" and self.mock_bodies:
            raise ValueError(f"mock_bodies is only for system 'mock', not {self.system!r}")
        if self.mock_bodies and "rigid_bodies" in self.config:
            raise ValueError("give the mock's bodies either as mock_bodies or as config.rigid_bodies, not both")
        for name in self.mock_bodies:
            if not name or len(name) > 99 or any(c in name for c in "();,") or name != name.strip():
                raise ValueError(
                    f"mock_bodies name {name!r}: 1-99 characters, no '(', ')', ';', ',' or surrounding spaces"
                )
        return self

    def backend_config(self) -> dict[str, str]:
        """The string dict handed to ``motioncapture.connect``."""
        cfg = dict(_DEFAULTS.get(self.system, {}))
        if self.system == "mock":
            cfg["frequency"] = str(self.mock_frequency_hz)
            if self.mock_bodies:
                cfg["rigid_bodies"] = ";".join(
                    f"{name}({','.join(repr(float(v)) for v in values)})" for name, values in self.mock_bodies.items()
                )
        else:
            cfg["hostname"] = self.hostname.strip()
        for key, value in self.config.items():
            cfg[key] = ("1" if value else "0") if isinstance(value, bool) else str(value)
        return cfg


def _check_value(where: str, value: ConfigValue, kind: type) -> None:
    if kind is bool:
        if not isinstance(value, bool) and str(value).lower() not in ("0", "1", "true", "false"):
            raise ValueError(f"{where} = {value!r}: expected true/false")
    elif kind is int:
        integer = isinstance(value, int) or (isinstance(value, str) and value.strip().lstrip("-").isdigit())
        if isinstance(value, bool) or not integer:
            raise ValueError(f"{where} = {value!r}: expected an integer")
        if where.endswith("frequency") and int(value) <= 0:
            raise ValueError(f"{where} = {value!r}: expected a positive integer [Hz]")

