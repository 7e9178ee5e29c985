name: duplicated-points
robot:
  model: comau-smartsix
  tool_xyz_m: [0.0, 0.0, 0.108]
  q_seed_rad: [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]
tray:
  row: {count: 4, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
slosh:
  eta_limit_m: 0.015
motion:
  kind: waypoints
  points_m: [[0.1508, -0.5, 1.2176], [0.4508, -0.5, 1.5176], [0.4508, -0.5, 1.5176], [0.1508, 0.5, 1.2176]]
