# liquid higher than the container wall: exit 2
name: broken-fill-above-wall
tray:
  row: {count: 2, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
  wall_height_m: 0.03
motion:
  kind: path
  control_points_m: [[0.5, -0.2, 1.3], [0.6, 0.0, 1.4], [0.5, 0.2, 1.3]]
slosh:
  eta_limit_m: 0.015
