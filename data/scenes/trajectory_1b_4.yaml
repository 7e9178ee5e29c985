# Thesis Trajectory 1B (ch. 3, assigned path): Path 1, yaw 0 -> 2 pi, 4 containers
# in a row at 150 mm, R 49 mm, h 80 mm, water, eta_limit 15 mm, L_p model in the OCP, free tray (no robot).
# Control points: shared/reference/README.md sec. 1 (MATRIX 'arc').
# Published (thesis table 3.x, MODEL.md sec. 6): see pipeline/bench.py PUBLISHED.
name: trajectory-1b-4
tray:
  row:
    count: 4
    pitch_m: 0.15
container:
  radius_m: 0.049
  fill_height_m: 0.08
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
  theta_rad: [0.0, 6.28318530718]
slosh:
  eta_limit_m: 0.015
  residual_ratio: 0.2
  verify_model: NL
optimizer:
  model: Lp
  n_intervals: 150
  jerk_weight_s6: 0.001
