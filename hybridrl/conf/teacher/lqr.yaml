# The slow-model LQR (hybridrl.teachers.lqr): a cheap teacher for smoke tests.
name: lqr
supported_n: [1, 2, 3]
canon: null
ik_starts: yaw
ik_accept_tol: 0.005   # m, best-residual IK admission (as conf/teacher/mpc.yaml; 0: the paper's rule)
estimator: false
gate_radius: 0.03
hysteresis_comp: false
