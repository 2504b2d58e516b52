"""Model-based controllers: PID, LQR, two-timescale MPC, pressure loops, estimator, IK."""
