# Paper experiment 1, decentralised: one `labctl agent` process per robot computes that robot's
# ADRC from its own pose and its leader's (Zenoh), the supervisor (`labctl run`) computes
# nothing for them: it routes the bus (Zenoh router on 127.0.0.1:7460, loopback only), records
# the agents' telemetry, owns the e-stop and the start/stop. Start, on the lab machine:
#   labctl run zenoh-agents-exp1-adrc                      # supervisor (router)
#   labctl agent zenoh-agents-exp1-adrc --robot R3         # one per robot (R3, R2, R1)
#   python -m labctl.drivers.zenoh_bus.robot --robot R1 --mode client --connect tcp/127.0.0.1:7460
# Across machines: listen on the lab network's address and enable agents.access_control
# (docs/zenoh-access-control.md) or TLS with client certificates; without authentication labctl
# refuses to listen beyond loopback unless the profile says `insecure: true`.
# (or real robots on the bus). Error-based ADRC with GPIO observers.
# Leader R3 tracks a circle of radius 0.5 m in 30 s (clockwise, so the followers, which
# keep their leader on their right at alpha* = pi/2, ride outside it); R2 follows R3 and R1 follows R2 at
# d* = 0.25 m with alpha* = pi/2 for t < 15 s, then pi/4. Gains of section 4.1.
# Units: metres, seconds, radians.
name: zenoh-agents-exp1-adrc
description: "Experiment 1 with one agent per robot on Zenoh, supervisor as router"
tick_s: 0.005
duration_s: 30.0
seed: 1
controller: adrc
geometry:            # not given by the paper: documented defaults
  front_point_l: 0.1     # m, distance of chi ahead of the axle midpoint
  wheel_radius: 0.045    # m
  wheel_base: 0.25       # m
  wheel_speed_max: 30.0  # rad/s (Pololu 37D 1:30 at 12 V: ~35 rad/s free run)
leader_gains:  {zeta: [7.0, 7.0], omega: [40.0, 40.0], wbar: [1.2, 1.2], extended_states: 1}
follower_gains: {zeta: [4.0, 4.0], omega: [30.0, 30.0], wbar: [1.2, 1.2], extended_states: 1}
pi_gains: {wbar: [1.2, 1.2]}
robots:
  - name: R3
    trajectory: {kind: circle, center: [0.0, 0.0], radius: 0.5, period_s: 30.0, clockwise: true}
    initial_pose: [0.52, 0.12, -1.50]
  - name: R2
    follows: R3
    formation:
      - {from_s: 0.0, d: 0.25, alpha: 1.5707963267948966}
      - {from_s: 15.0, d: 0.25, alpha: 0.7853981633974483}
    initial_pose: [0.78, 0.15, -1.65]
  - name: R1
    follows: R2
    formation:
      - {from_s: 0.0, d: 0.25, alpha: 1.5707963267948966}
      - {from_s: 15.0, d: 0.25, alpha: 0.7853981633974483}
    initial_pose: [1.03, 0.16, -1.45]
plant:
  substeps: 2
  motor_time_constant_s: 0.02
  command_delay_ticks: 1
  position_noise_m: 0.0005
  heading_noise_rad: 0.002
  slip: {longitudinal: 0.05, lateral: 0.03, variation: 0.5, period_s: 6.0}
drivers:
  # the supervisor: a Zenoh router the agents and robots connect to; it sees every pose
  pose_source: {driver: zenoh, mode: router, listen: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
  default_link: {driver: zenoh, mode: router, listen: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
  preflight_timeout_s: 20.0
agents:
  robots: [R3, R2, R1]
  lab: lab
  supervisor_bus: {mode: router, listen: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
  bus: {mode: client, connect: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
  drivers:
    pose_source: {driver: zenoh, mode: client, connect: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
    default_link: {driver: zenoh, mode: client, connect: ["tcp/127.0.0.1:7460"], multicast_scouting: false, gossip_scouting: false}
    preflight_timeout_s: 20.0
  leader_timeout_s: 0.1
  wait_for_start: true
metrics:
  windows_s: [[0.0, 30.0], [5.0, 15.0], [20.0, 30.0]]
  position_band_m: 0.01
  distance_band_m: 0.01
  angle_band_rad: 0.05
