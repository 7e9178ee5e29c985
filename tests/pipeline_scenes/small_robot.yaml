# A small robot scene for the end-to-end tests: the Comau SMART-SiX carries 2 containers along the
# first quarter of the thesis' Path 1 (MATRIX arc control points), yaw 0 -> 0.5 rad.
name: small-robot
robot:
  model: comau-smartsix
  tool_xyz_m: [0.0, 0.0, 0.108]
  q_seed_rad: [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]
tray:
  row: {count: 2, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
motion:
  kind: path
  control_points_m:
  - [0.1508, -0.6, 1.2176]
  - [0.309971, -0.571156, 1.309497]
  - [0.455164, -0.486296, 1.393324]
  - [0.570504, -0.353739, 1.459916]
  - [0.64468, -0.186487, 1.502742]
  theta_rad: [0.0, 0.5]
slosh:
  eta_limit_m: 0.015
optimizer:
  model: Lp
  n_intervals: 60
export:
  rate_hz: 500.0
  hold_s: 1.0
  controller_units: deg
  joint_offsets_rad: [0.6, 0.0, 0.0, 0.0, 0.0, 0.0]
