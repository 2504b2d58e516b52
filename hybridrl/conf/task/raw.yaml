# The MDP's task: FK of uniform collision-free configurations with lengths above rest.
name: raw
sampler: raw           # key of hybridrl.envs.goals.GOAL_SAMPLERS
