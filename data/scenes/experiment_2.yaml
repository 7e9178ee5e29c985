# Thesis ch. 5 experiment, Trajectory 2 on the Comau SMART-SiX: 8 containers at 90 mm,
# R 35 mm, h 40 mm, water, eta_limit 15 mm (the thesis also ran 25 mm), NL model, Comau joint limits.
# Robot base / tool / IK seed as the MATRIX arc scene (shared/reference/README.md sec. 1).
# Measured optimized t_end (15 mm): 1A 2.01 s, 1B 2.52 s, 2 4.24 s (reference README sec. 3).
name: experiment-2
robot:
  model: comau-smartsix
  base_xyz_m: [0.0, 0.0, 0.0]
  tool_xyz_m: [0.0, 0.0, 0.108]
  tool_rpy_rad: [0.0, 0.0, 0.0]
  q_seed_rad: [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]
tray:
  row:
    count: 8
    pitch_m: 0.09
container:
  radius_m: 0.035
  fill_height_m: 0.04
  liquid:
    density_kg_m3: 1000.0
    viscosity_pa_s: 0.001
motion:
  kind: path
  control_points_m:
  - [0.1508, -0.5, 1.2176]
  - [0.1508, -0.5, 1.2176]
  - [0.1508, -0.5, 1.4176]
  - [0.1508, -0.5, 1.4176]
  - [0.4508, -0.5, 1.5176]
  - [0.4508, -0.5, 1.5176]
  - [0.4508, -0.2, 1.4176]
  - [0.4508, -0.2, 1.4176]
  - [0.3508, -0.2, 1.4176]
  - [0.3508, -0.2, 1.4176]
  - [0.3508, 0.2, 1.5176]
  - [0.3508, 0.2, 1.5176]
  - [0.6508, 0.2, 1.6176]
  - [0.6508, 0.2, 1.6176]
  - [0.6508, 0.5, 1.7176]
  - [0.6508, 0.5, 1.7176]
  - [0.1508, 0.5, 1.5176]
  - [0.1508, 0.5, 1.5176]
  - [0.1508, 0.5, 1.2176]
  - [0.1508, 0.5, 1.2176]
  theta_rad: [0.0, 3.14159265359]
slosh:
  eta_limit_m: 0.015
  residual_ratio: 0.2
  verify_model: NL
optimizer:
  model: NL
  n_intervals: 150
  jerk_weight_s6: 0.001
