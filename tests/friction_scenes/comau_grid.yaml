# The issue-14 case: 5 containers on the Comau, mu 0.3, IPOPT + Hermite-Simpson
name: comau-grid-mu03
robot:
  model: comau-smartsix
  base_xyz_m:
  - 0.0
  - 0.0
  - 0.0
  tool_xyz_m:
  - 0.0
  - 0.0
  - 0.108
  tool_rpy_rad:
  - 0.0
  - 0.0
  - 0.0
  q_seed_rad:
  - 1.319143
  - -0.329823
  - -2.086285
  - 0.0
  - -1.756462
  - 1.822449
tray:
  containers_xy_m:
  - - -0.092165
    - -0.06878
  - - 0.092165
    - 0.06878
  - - -0.092165
    - 0.06878
  - - 0.092165
    - -0.06878
  - - 0.0
    - 0.0
container:
  radius_m: 0.035
  fill_height_m: 0.049
  liquid:
    density_kg_m3: 998.2071
    viscosity_pa_s: 0.001
  friction:
    mu: 0.3
    mass_kg: 0.197
    com_height_m: 0.0281
motion:
  kind: path
  control_points_m:
  - - 0.1508
    - -0.6
    - 1.2176
  - - 0.309971
    - -0.571156
    - 1.309497
  - - 0.455164
    - -0.486296
    - 1.393324
  - - 0.570504
    - -0.353739
    - 1.459916
  - - 0.64468
    - -0.186487
    - 1.502742
  - - 0.670415
    - -0.000943
    - 1.5176
  - - 0.645185
    - 0.184692
    - 1.503033
  - - 0.571466
    - 0.352213
    - 1.460471
  - - 0.456487
    - 0.485188
    - 1.394088
  - - 0.311525
    - 0.570576
    - 1.310395
  - - 0.1508
    - 0.6
    - 1.2176
  theta_rad:
  - 0.0
  - 3.14159265359
slosh:
  eta_limit_m: 0.015
  residual_ratio: 0.2
  verify_model: NL
  rest_s: 1.0
optimizer:
  model: NL
  n_intervals: 150
  jerk_weight_s6: 0.01
  jerk_cost: mean
  jerk_max: 1000.0
  transcription: hermite-simpson
  solver: ipopt
export:
  rate_hz: 5000.0
  hold_s: 0.0
  plots: false
  mcap: false
