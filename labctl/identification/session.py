"""The edges of identification: a recorded session in, a plant section (or a whole profile) out.

A session's log holds, per tick, the applied commands and the pose frame the tick read
(labctl.session.reader); only those are used — never the simulator's ground truth, so a
``labctl sim`` session is identified exactly as a ``labctl run`` one. The plant section is the
session profile's own with the identified fields replaced; slopes and substeps are kept (the
fit does not identify slopes: it takes the profile's slopes as known, subtracts their drift from
the measured motion, and what is left over shows in the slip and φ statistics).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from labctl.errors import LabctlError
from labctl.identification.estimate import Identification, identify
from labctl.identification.fit import IdentificationError, RunData, prepare
from labctl.identification.model import Wheels
from labctl.profile import PlantSpec, Profile, parse_profile

PLANT_FIELDS = ("motor_time_constant_s", "command_delay_ticks", "wheel_speed_scale", "position_noise_m", "heading_noise_rad")
SLIP_FIELDS = ("longitudinal", "lateral", "variation", "period_s")


def session_data(path: str | Path) -> tuple[Profile, RunData, list[str]]:
    """(recorded profile, run data, robots used) of a session folder; robots that were never
    commanded (not controlled by this run) are left out. SessionError / IdentificationError
    (exit 2) naming what is missing."""
    from labctl.session.reader import read_session

    session = read_session(path)
    log = session.to_runlog()
    commanded = np.isfinite(log.command).all(axis=2).any(axis=0)
    if not commanded.any():
        raise IdentificationError(f"{session.path}: no robot has an applied command in the log")
    g = session.profile.geometry
    wheels = Wheels(g.wheel_radius, g.wheel_base, g.wheel_speed_max, session.profile.tick_s, session.profile.plant.substeps)
    keep = np.flatnonzero(commanded)
    pose = log.pose_measured[:, keep]
    data = prepare(log.command[:, keep], pose, wheels, slope_drift(session.profile, pose))
    return session.profile, data, [log.names[i] for i in keep]


def slope_drift(profile: Profile, pose: np.ndarray) -> np.ndarray | None:
    """The displacement per tick [m, world frame] the profile's slopes give at the measured poses
    (ticks, robots, 3), as the simulator evaluates it (at the start of each tick); None without slopes."""
    from labctl.build import build_plant

    slopes = build_plant(profile).config.slopes
    if not slopes:
        return None
    drift = np.zeros(pose.shape[:2] + (2,))
    for k in range(pose.shape[0]):
        for j in range(pose.shape[1]):
            x, y = pose[k, j, 0], pose[k, j, 1]
            if np.isfinite(x) and np.isfinite(y):
                drift[k, j] = [sum(c) for c in zip(*(s.drift(x, y) for s in slopes))]
    return drift * profile.tick_s


def identify_session(path: str | Path, replicates: int = 200, max_delay: int = 8, seed: int = 0) -> tuple[Profile, Identification, list[str]]:
    """Identify a session's plant (labctl.identification.estimate.identify), delays 0..max_delay ticks."""
    profile, data, robots = session_data(path)
    slip = profile.plant.slip
    try:
        result = identify(data, max_delay=max_delay, replicates=replicates, seed=seed, slip_prior=(0.0, slip.period_s))
    except IdentificationError as exc:
        raise IdentificationError(f"{path}: {exc}") from None
    return profile, result, robots


def _round(value: float, digits: int = 4) -> float:
    return float(f"{value:.{digits}g}")


def plant_section(profile: Profile, result: Identification) -> PlantSpec:
    """The session profile's plant with the identified fields; LabctlError naming a field the
    identification put outside the profile's ranges."""
    data = profile.plant.model_dump(mode="json")
    for name in PLANT_FIELDS:
        value = result.value(name)
        data[name] = round(value) if name == "command_delay_ticks" else _round(max(value, 0.0))
    data["slip"] = {name: _round(result.value(f"slip.{name}")) for name in SLIP_FIELDS}
    data["slip"]["longitudinal"] = max(data["slip"]["longitudinal"], 0.0)
    data["slip"]["variation"] = min(max(data["slip"]["variation"], 0.0), 1.0)
    try:
        return PlantSpec.model_validate(data)
    except ValueError as exc:
        raise LabctlError(f"the identified plant is outside the profile's ranges: {' '.join(str(exc).split())}") from None


def identified_profile(profile: Profile, plant: PlantSpec) -> Profile:
    """The session's profile with ``plant`` (named ``<name>-identified``)."""
    data = profile.model_dump(mode="json")
    data["plant"] = plant.model_dump(mode="json")
    data["name"] = f"{profile.name[:53]}-identified"
    return parse_profile(data, "identified profile")
