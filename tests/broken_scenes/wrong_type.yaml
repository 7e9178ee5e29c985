# container.radius_m is a string: exit 2 naming the key
name: broken-wrong-type
tray:
  row: {count: 2, pitch_m: 0.09}
container:
  radius_m: "thirty-five millimetres"
  fill_height_m: 0.04
motion:
  kind: path
  control_points_m: [[0.5, -0.2, 1.3], [0.6, 0.0, 1.4], [0.5, 0.2, 1.3]]
slosh:
  eta_limit_m: 0.015
