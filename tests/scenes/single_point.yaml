name: single-point
tray:
  row: {count: 4, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
slosh:
  eta_limit_m: 0.015
motion:
  kind: waypoints
  points_m: [[0.0, 0.0, 0.0]]
