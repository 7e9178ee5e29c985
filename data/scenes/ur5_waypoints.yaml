# A UR5 (example-robot-data's ur5_robot.urdf, unmodified; pip install example-robot-data) carries a
# tray of 3 containers through 3 waypoints. The URDF has 3 leaf links (ee_link, base, tool0): the
# tray sits on tool0, 5 cm out along its z axis, which points up in this posture.
name: ur5-waypoints
robot:
  model: example-robot-data:ur5
  tip_frame: tool0
  tool_xyz_m: [0.0, 0.0, 0.05]
  q_seed_rad: [0.0, -1.3294, 1.9084, -2.1498, 1.5708, -1.5708]
tray:
  row: {count: 3, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
motion:
  kind: waypoints
  points_m:
  - [0.525, 0.109, 0.42]
  - [0.48, 0.28, 0.48]
  - [0.33, 0.42, 0.44]
  theta_rad: [0.0, 0.6]
slosh:
  eta_limit_m: 0.015
optimizer:
  model: Lp
  n_intervals: 60
