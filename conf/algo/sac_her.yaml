# SAC + HER on the goal env (hybridrl.algos.sac_her): the paper's model-free baseline.
name: sac_her
frames: ${budget.sac_frames}  # env steps in total
envs: 16                # parallel envs
init_random_frames: 2000  # uniform random actions first
batch_size: 256
utd: 0.25               # gradient steps per env step
lr: 3.0e-4
gamma: 0.99
tau: 0.005              # target-network Polyak rate
alpha_init: 0.2
critic_widths: [256, 256]
buffer_size: 1000000
her_ratio: 0.8
her_strategy: future    # future | final | episode | random
goal_space: task        # task (p_goal) | joint (q_goal in the observation, joint-space reward)
log_every: 1000         # env steps between log lines
