# a 10 nm sloshing limit: no plan meets it (exit 3, report.json says why)
name: broken-eta-infeasible
tray:
  row: {count: 2, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
motion:
  kind: path
  control_points_m:
  - [0.5, -0.2, 1.3]
  - [0.6, -0.1, 1.35]
  - [0.65, 0.0, 1.4]
  - [0.6, 0.1, 1.35]
  - [0.5, 0.2, 1.3]
  theta_rad: [0.0, 1.0]
slosh:
  eta_limit_m: 1.0e-8
