# slosh.eta_limit_m is NaN: exit 2 naming the key
name: broken-nan
tray:
  row: {count: 2, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
motion:
  kind: path
  control_points_m: [[0.5, -0.2, 1.3], [0.6, 0.0, 1.4], [0.5, 0.2, 1.3]]
slosh:
  eta_limit_m: .nan
