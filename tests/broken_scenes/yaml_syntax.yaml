# unbalanced bracket: exit 2 naming the file and line
name: broken-yaml
tray:
  row: {count: 2, pitch_m: 0.09
container: [
