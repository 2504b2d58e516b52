# The two-timescale MPC (hybridrl.teachers.mpc), the real teacher.
name: mpc
supported_n: [1, 2, 3] # arms this teacher is set up for
canon: null            # first | pressure_aware (null: by task, pressure_aware on widened)
ik_starts: yaw         # home | yaw | null (paper: home at N<=2, yaw at N>=3); at N=2 yaw admits 98 % of raw goals, home 89 %
ik_accept_tol: 0.005   # m, first rule: no start converged (1 mm) -> admit the lowest-residual posture below this (0: the paper's, reject); at N=2 all raw goals then admitted
estimator: false       # integral action (gated disturbance estimator)
gate_radius: 0.03      # m, estimator integrates only within this distance of the goal
hysteresis_comp: false
horizon: 25            # outer QP stages
inertia_scaling: true  # joint torque deviations scaled by M_jj(q) / M_jj(q_ref) (false: the paper's MPC); removes the N=2 base-yaw limit cycle
observer: true         # the MPC's model-based disturbance observer (hybridrl.teachers.observer; false: the paper's MPC)
observer_T: 0.01       # s, the observer's filter time constant on the joints
observer_T_bellows: 0.05  # s, on the bellows
observer_channels: all # all | joints (the channels the observer corrects)
