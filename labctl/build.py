"""Assemble the pure core (controllers, formation, plant) from a validated profile."""

from __future__ import annotations

import math

from labctl.core.control import FollowerADRC, FollowerPI, LeaderADRC, LeaderPI
from labctl.core.formation import FollowerLaw, FormationController, LeaderLaw
from labctl.profile import Profile
from labctl.sim.plant import Plant, PlantConfig, SlipModel, SlopeRegion
from labctl.sim.plant_array import ArrayPlant, make_plant


def build_formation_controller(profile: Profile) -> FormationController:
    """Every robot's control law (ADRC or PI per ``profile.controller``) at tick ``profile.tick_s``."""
    graph = profile.graph()
    h = profile.tick_s
    l = profile.geometry.front_point_l
    lg, fg = profile.leader_gains, profile.follower_gains
    view_margin = profile.safety.out_of_view_margin_rad
    leader_law: LeaderLaw
    if profile.controller == "adrc":
        leader_law = LeaderADRC(l, h, lg.zeta, lg.omega, lg.wbar, lg.extended_states, lg.saturation_aware)
    else:
        leader_law = LeaderPI(l, h, profile.pi_gains.wbar)
    follower_laws: dict[str, FollowerLaw] = {}
    for name in graph.followers():
        if profile.controller == "adrc":
            follower_laws[name] = FollowerADRC(
                l, h, fg.zeta, fg.omega, fg.wbar, fg.extended_states, profile.singular_margin, view_margin,
                fg.saturation_aware,
            )
        else:
            follower_laws[name] = FollowerPI(l, h, profile.pi_gains.wbar, profile.singular_margin, view_margin)
    wheels = profile.geometry.wheels()
    return FormationController(
        graph,
        profile.trajectory(),
        profile.schedules(),
        leader_law,
        follower_laws,
        {r.name: wheels for r in profile.robots},
        l,
    )


def build_plant(profile: Profile, vectorised: bool | None = None) -> Plant | ArrayPlant:
    """The simulated floor with the profile's robots at their initial poses (arrays for large
    formations: :func:`labctl.sim.plant_array.make_plant`; ``vectorised`` forces a path)."""
    spec = profile.plant
    config = PlantConfig(
        h=profile.tick_s,
        substeps=spec.substeps,
        motor_time_constant_s=spec.motor_time_constant_s,
        command_delay_ticks=spec.command_delay_ticks,
        wheel_speed_scale=spec.wheel_speed_scale,
        position_noise_m=spec.position_noise_m,
        heading_noise_rad=spec.heading_noise_rad,
        slip=SlipModel(spec.slip.longitudinal, spec.slip.lateral, spec.slip.variation, spec.slip.period_s),
        slopes=tuple(
            SlopeRegion(
                s.x[0], s.x[1], s.y[0], s.y[1],
                angle_rad=math.radians(s.angle_deg),
                downhill_rad=math.radians(s.downhill_deg),
                drift_gain_mps=s.drift_gain_mps,
                edge_m=s.edge_m,
            )
            for s in spec.slopes
        ),
        seed=profile.seed,
    )
    wheels = profile.geometry.wheels()
    poses = profile.initial_poses()
    return make_plant(config, {name: (poses[name], wheels) for name in profile.graph().order}, vectorised)
