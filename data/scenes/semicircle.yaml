# Thesis sec. 3.3.1 (fig. 3.3, 3.5): one container at O' on a semicircle of radius r = 0.4 m in a plane
# inclined gamma = pi/2 to the horizontal (a vertical arch: start (0,0,0), top (0,0.4,0.4), end (0,0.8,0)).
# R 49 mm; fill h 80 mm (our choice: the thesis' container of chapters 2-4, 3.05 Hz); water; eta_limit 30 mm;
# no yaw (the thesis does not rotate the tray here; with one container at O' yaw adds only a vortex term).
# Path: clamped uniform degree-4 B-spline over 11 control points, least-squares fit to phi = pi s with the
# end points fixed (pipeline.batch.semicircle_control_points_m): radial error < 1e-6 m.
# Thesis answer: t_end 1.5319 s (best of the six initial laws), 1.7239 s from the others.
name: semicircle
tray:
  containers_xy_m:
  - [0.0, 0.0]
container:
  radius_m: 0.049
  fill_height_m: 0.08
  liquid:
    density_kg_m3: 1000.0
    viscosity_pa_s: 0.001
motion:
  kind: path
  control_points_m:
  - [0.0, 0.0, 0.0]
  - [0.0, 1.38e-06, 0.044880214]
  - [0.0, 0.013425835, 0.134650324]
  - [0.0, 0.073842249, 0.260100226]
  - [0.0, 0.218995934, 0.375860028]
  - [0.0, 0.4, 0.417170509]
  - [0.0, 0.581004066, 0.375860028]
  - [0.0, 0.726157751, 0.260100226]
  - [0.0, 0.786574165, 0.134650324]
  - [0.0, 0.79999862, 0.044880214]
  - [0.0, 0.8, 0.0]
  theta_rad: [0.0, 0.0]
slosh:
  eta_limit_m: 0.03
  residual_ratio: 0.2
  verify_model: NL
optimizer:
  model: Lp
  n_intervals: 150
  jerk_weight_s6: 0.001
  # The thesis' transcription (RK4 multiple shooting, as the thesis-style baseline of the bench),
  # solved stage by stage by FATROP: the same t_end as Hermite-Simpson + IPOPT here (1.41580 s).
  transcription: rk4
  solver: fatrop
