# @package _global_
# Three segments (presets(3)): the paper's final N = 3 student, [1024]*3 with (sin, cos).
arm:
  n: 3
student:
  widths: [1024, 1024, 1024]
  encode: sincos
