# N = 3 narrow task: goals whose canonical posture holds within 80 % of the limits.
name: narrow
sampler: narrow        # key of hybridrl.envs.goals.GOAL_SAMPLERS
