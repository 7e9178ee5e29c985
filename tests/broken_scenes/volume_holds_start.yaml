# The first way-volume (0.32 m around points_m[1]) contains the start point: exit 2 naming motion.points_m[1].
name: volume-holds-start
tray: {row: {count: 2, pitch_m: 0.12}}
container: {radius_m: 0.049, fill_height_m: 0.08}
motion:
  kind: volumes
  points_m: [[0.0, 0.0, 1.2], [0.25, 0.15, 1.3], [0.5, 0.0, 1.2]]
  volume_radius_m: 0.32
  optimize_path: true
slosh: {eta_limit_m: 0.015}
