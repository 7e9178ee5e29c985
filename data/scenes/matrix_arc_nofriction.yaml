# The MATRIX 'arc' scene exactly as shared/reference/README.md sec. 1 gives it (the thesis' Path 1, yaw 0 -> pi):
# Comau SMART-SiX at the origin, tray 0.108 m along the flange z, 4 containers on the tray diagonals
# 0.115 m from O', R 35 mm, h 49 mm, water 998.2071 kg/m^3 / 0.001 Pa s, eta <= 15 mm, residual <= 3 mm,
# |jerk of s| <= 1000, cost T + 1e-2 mean(u^2) (MATRIX's). Plain clamped degree-4 spline (MATRIX shifts its end knots by 1e-3; we do not):
# length 1.8456 m (MATRIX's, 3.9 mm shorter at each end: 1.8379 m). MATRIX's answer: t_end 1.8413 s (solve ~185 s in MATLAB).
# Same scene without the friction (non-slip / non-tip / non-twist) constraints.
name: matrix-arc-nofriction
robot:
  model: comau-smartsix
  base_xyz_m: [0.0, 0.0, 0.0]
  tool_xyz_m: [0.0, 0.0, 0.108]
  tool_rpy_rad: [0.0, 0.0, 0.0]
  q_seed_rad: [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]
tray:
  containers_xy_m:
  - [-0.092165, -0.06878]
  - [0.092165, 0.06878]
  - [-0.092165, 0.06878]
  - [0.092165, -0.06878]
container:
  radius_m: 0.035
  fill_height_m: 0.049
  liquid:
    density_kg_m3: 998.2071
    viscosity_pa_s: 0.001
motion:
  kind: path
  control_points_m:
  - [0.1508, -0.6, 1.2176]
  - [0.309971, -0.571156, 1.309497]
  - [0.455164, -0.486296, 1.393324]
  - [0.570504, -0.353739, 1.459916]
  - [0.64468, -0.186487, 1.502742]
  - [0.670415, -0.000943, 1.5176]
  - [0.645185, 0.184692, 1.503033]
  - [0.571466, 0.352213, 1.460471]
  - [0.456487, 0.485188, 1.394088]
  - [0.311525, 0.570576, 1.310395]
  - [0.1508, 0.6, 1.2176]
  theta_rad: [0.0, 3.14159265359]
slosh:
  eta_limit_m: 0.015
  residual_ratio: 0.2
  verify_model: NL
optimizer:
  model: NL
  n_intervals: 150
  jerk_weight_s6: 0.01
  jerk_cost: mean
  jerk_max: 1000.0
  # RK4 multiple shooting solved stage by stage by FATROP: the same t_end as Hermite-Simpson +
  # IPOPT on this scene (to 1e-5 s), in about half the solve time (docs/RESULTS.md).
  transcription: rk4
  solver: fatrop
