# @package _global_
# Two segments (presets(2)): the paper's N = 2 distillation.
arm:
  n: 2
student:
  widths: [256, 256]
