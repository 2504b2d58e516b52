# The slow-model LQR (hybridrl.teachers.lqr): a cheap teacher for smoke tests.
name: lqr
supported_n: [1, 2, 3]
canon: null
ik_starts: yaw
estimator: false
gate_radius: 0.03
hysteresis_comp: false
