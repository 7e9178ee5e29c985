# Thesis ch. 5 experiment, Trajectory 1A on the Comau SMART-SiX: 8 containers at 90 mm,
# R 35 mm, h 40 mm, water, eta_limit 15 mm (the thesis also ran 25 mm), NL model, Comau joint limits.
# Robot base / tool / IK seed as the MATRIX arc scene (shared/reference/README.md sec. 1).
# Measured optimized t_end (15 mm): 1A 2.01 s, 1B 2.52 s, 2 4.24 s (reference README sec. 3).
name: experiment-1a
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
  jerk_weight_s6: 0.001
