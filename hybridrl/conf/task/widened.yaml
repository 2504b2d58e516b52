# N = 3 widened task: goals admitted by their best (pressure-aware) posture.
name: widened
sampler: widened       # key of hybridrl.envs.goals.GOAL_SAMPLERS
