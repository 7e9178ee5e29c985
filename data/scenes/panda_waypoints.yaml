# A Franka Panda (example-robot-data's panda.urdf, unmodified; pip install example-robot-data), 7
# joints, carries a tray of 3 containers through 3 waypoints. The tray hangs on panda_hand (the
# fingers, prismatic and mimic joints, are another branch and are dropped), 10 cm along the hand's
# z axis, turned over (the hand points down, the tray stays upright). The 7th joint is resolved by
# the configuration nearest q_seed_rad (README, "Redundant arms").
name: panda-waypoints
robot:
  model: example-robot-data:panda
  tip_frame: panda_hand
  tool_xyz_m: [0.0, 0.0, 0.1]
  tool_rpy_rad: [3.14159265359, 0.0, 0.0]
  q_seed_rad: [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785]
tray:
  row: {count: 3, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
motion:
  kind: waypoints
  points_m:
  - [0.46, 0.0, 0.35]
  - [0.45, 0.15, 0.4]
  - [0.35, 0.3, 0.36]
  theta_rad: [0.0, 0.5]
slosh:
  eta_limit_m: 0.015
optimizer:
  model: Lp
  n_intervals: 60
