# Paper experiment 2 (section 4.3): a 10 degree slope the formation climbs, error-based ADRC with GPIO observers.
# Leader R3 tracks a circle of radius 0.5 m in 30 s (clockwise, so the followers, which
# keep their leader on their right at alpha* = pi/2, ride outside it); R2 follows R3 and R1 follows R2 at
# d* = 0.25 m with alpha* = pi/2 for t < 15 s, then pi/4. Gains of section 4.1.
# Units: metres, seconds, radians.
name: paper-exp2-adrc
description: "Experiment 2 of the paper (10 degree slope), ADRC/GPIO at the paper's gains"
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
  slopes:
    # 10 degree ramp across the right of the circle; downhill towards +y, so robots
    # moving clockwise (towards -y there) climb it. Drift inside: 0.25 m/s * sin(10 deg) = 43 mm/s.
    - {x: [0.15, 1.4], y: [-0.45, 0.45], angle_deg: 10.0, downhill_deg: 90.0, drift_gain_mps: 0.25, edge_m: 0.05}
metrics:
  windows_s: [[0.0, 30.0], [5.0, 15.0], [20.0, 30.0]]
  position_band_m: 0.01
  distance_band_m: 0.01
  angle_band_rad: 0.05
