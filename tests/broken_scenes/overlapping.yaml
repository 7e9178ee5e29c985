# pitch smaller than a container diameter: exit 2 naming tray.row.pitch_m
name: broken-overlap
tray:
  row: {count: 3, pitch_m: 0.05}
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
  eta_limit_m: 0.015
