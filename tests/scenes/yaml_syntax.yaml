name: yaml-syntax
tray: {row: {count: 4, pitch_m: 0.09}
container: [radius_m: 0.035
