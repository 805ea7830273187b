# Paper experiment 1 in the paper's lab: VICON motion capture (5 ms frames) through
# libmotioncapture in a child process, robots reached over Bluetooth SPP (ESP32 bridge to the
# motor board) on /dev/rfcomm0..2, wire protocol in drivers/bluetooth/PROTOCOL.md.
# See the README "Running the real lab" for pairing and binding rfcomm.
# Error-based ADRC with GPIO observers.
# Leader R3 tracks a circle of radius 0.5 m in 30 s (clockwise, so the followers, which
# keep their leader on their right at alpha* = pi/2, ride outside it); R2 follows R3 and R1 follows R2 at
# d* = 0.25 m with alpha* = pi/2 for t < 15 s, then pi/4. Gains of section 4.1.
# Units: metres, seconds, radians.
name: lab-vicon-bluetooth-exp1-adrc
description: "Experiment 1 in the VICON + Bluetooth lab"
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
  pose_source: {driver: mocap, system: vicon, hostname: "192.168.10.1:801", up_axis: z, frame_timeout_s: 0.5}
  links:
    - {robot: R1, driver: bluetooth, port: /dev/rfcomm0, robot_id: 1}
    - {robot: R2, driver: bluetooth, port: /dev/rfcomm1, robot_id: 2}
    - {robot: R3, driver: bluetooth, port: /dev/rfcomm2, robot_id: 3}
  bodies: {R1: robot1, R2: robot2, R3: robot3}   # VICON subject names
  preflight_timeout_s: 10.0
metrics:
  windows_s: [[0.0, 30.0], [5.0, 15.0], [20.0, 30.0]]
  position_band_m: 0.01
  distance_band_m: 0.01
  angle_band_rad: 0.05
