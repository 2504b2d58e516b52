# The two-timescale MPC (hybridrl.teachers.mpc), the real teacher.
name: mpc
supported_n: [1, 2, 3] # arms this teacher is set up for
canon: null            # first | pressure_aware (null: by task, pressure_aware on widened)
estimator: false       # integral action (gated disturbance estimator)
gate_radius: 0.03      # m, estimator integrates only within this distance of the goal
hysteresis_comp: false
horizon: 25            # outer QP stages
