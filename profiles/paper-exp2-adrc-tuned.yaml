# Tuned by `labctl tune` from paper-exp2-adrc: optuna TPE (sampler seed 0), 96 trials on seeds 1-2
# (38 refused by the stability certificate (with min_gain_margin_db 12.5, min_phase_margin_deg 46, min_delay_margin_ticks 11) before simulating, 0 diverged, 12 over the effort limit); tuned: leader_gains, follower_gains.
# Objective: mean ln(RMS / RMS at the base gains) over every robot, error signal and metric window,
# + 1 max(0, ln E) + 20 max(0, ln E - ln 1.2); E = the worst robot's effort ratio, max(omega RMS, per-tick command change).
# Checked on seeds 1000-1004 (not tuned on), measured error as `labctl sim` reports it:
#   leader R3 position RMS 0-30s 10.01 -> 4.20 mm, 5-15s 7.13 -> 0.92 mm, 20-30s 6.86 -> 0.86 mm; effort ratio 1.03.
# Reproduce: labctl tune paper-exp2-adrc --trials 48 --seeds 2 --limit min_gain_margin_db=12.5 --limit min_phase_margin_deg=46 --limit min_delay_margin_ticks=11 --out profiles/paper-exp2-adrc-tuned.yaml
name: paper-exp2-adrc-tuned
description: 'paper-exp2-adrc with gains tuned by labctl tune (how: the header above)'
tick_s: 0.005
duration_s: 30.0
seed: 1
controller: adrc
geometry: {front_point_l: 0.1, wheel_radius: 0.045, wheel_base: 0.25, wheel_speed_max: 30.0}
leader_gains:
  zeta: [2.38, 2.38]
  omega: [10.2, 10.2]
  wbar: [1.28, 1.28]
  extended_states: 2
  saturation_aware: false
follower_gains:
  zeta: [1.17, 1.17]
  omega: [15.1, 15.1]
  wbar: [1.33, 1.33]
  extended_states: 1
  saturation_aware: false
pi_gains:
  wbar: [1.2, 1.2]
robots:
- name: R3
  trajectory:
    kind: circle
    center: [0.0, 0.0]
    radius: 0.5
    period_s: 30.0
    clockwise: true
  initial_pose: [0.52, 0.12, -1.5]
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
  - x: [0.15, 1.4]
    y: [-0.45, 0.45]
    angle_deg: 10.0
    downhill_deg: 90.0
    drift_gain_mps: 0.25
    edge_m: 0.05
metrics:
  windows_s:
  - [0.0, 30.0]
  - [5.0, 15.0]
  - [20.0, 30.0]
  position_band_m: 0.01
  distance_band_m: 0.01
  angle_band_rad: 0.05
