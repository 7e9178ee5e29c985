name: nothing-to-move
tray:
  row: {count: 4, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
slosh:
  eta_limit_m: 0.015
motion:
  kind: path
  control_points_m: [[0.5, 0.0, 1.3], [0.5, 0.0, 1.3]]
