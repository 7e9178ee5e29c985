# optimize_path with kind path (the path is fixed there): exit 2 naming motion.optimize_path.
name: optimize-fixed-path
tray: {row: {count: 2, pitch_m: 0.12}}
container: {radius_m: 0.049, fill_height_m: 0.08}
motion:
  kind: path
  control_points_m: [[0.0, 0.0, 1.2], [0.25, 0.15, 1.3], [0.5, 0.0, 1.2]]
  optimize_path: true
slosh: {eta_limit_m: 0.015}
