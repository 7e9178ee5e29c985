# Thesis Trajectory 2 (ch. 3, assigned path): Path 2, yaw 0 -> pi, 6 containers
# in a row at 150 mm, R 49 mm, h 80 mm, water, eta_limit 15 mm, L_p model in the OCP, free tray (no robot).
# Control points: shared/reference/README.md sec. 2 (each point used twice).
# Published (thesis table 3.x, MODEL.md sec. 6): see pipeline/bench.py PUBLISHED.
name: trajectory-2-6
tray:
  row:
    count: 6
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
  model: Lp
  n_intervals: 150
  jerk_weight_s6: 0.001
