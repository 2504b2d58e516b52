# @package _global_
# One segment (presets(1)).
arm:
  n: 1
student:
  widths: [256, 256]
