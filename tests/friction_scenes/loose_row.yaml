# Three loosely placed containers in a row on a free tray, low friction (mu 0.12): the non-slip
# row binds, sloshing does not (eta_limit 40 mm). Exported at 5 kHz for the re-simulation test.
name: loose-row
tray:
  row: {count: 3, pitch_m: 0.09}
container:
  radius_m: 0.035
  fill_height_m: 0.04
  friction: {mu: 0.12, mass_kg: 0.2, com_height_m: 0.03}
motion:
  kind: path
  control_points_m:
  - [0.0, 0.0, 1.0]
  - [0.15, 0.0, 1.0]
  - [0.3, 0.1, 1.0]
  - [0.4, 0.25, 1.0]
  - [0.45, 0.4, 1.0]
  theta_rad: [0.0, 1.0]
slosh:
  eta_limit_m: 0.04
  rest_s: 1.0
optimizer:
  model: NL
  n_intervals: 60
export:
  rate_hz: 5000.0
  hold_s: 0.0
  plots: true
  mcap: false
