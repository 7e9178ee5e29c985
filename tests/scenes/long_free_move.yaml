name: long-free-move
tray:
  row: {count: 4, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
slosh:
  eta_limit_m: 0.015
motion:
  kind: waypoints
  points_m: [[0.0, 0.0, 0.0], [20.0, 5.0, 0.0], [40.0, 0.0, 1.0]]
  theta_rad: [0.0, 12.566370614359172]
