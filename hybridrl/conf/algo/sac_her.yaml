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
her_settle: exact       # exact: relabelled transitions get the settle bonus and termination of the new goal (from the stored window of achieved goals) | none: no bonus, stored flags
obs_norm: task          # task: actor and critic inputs normalized by the task's scales (goal spread for positions, exploration data for velocities), set at the first update | none: raw SI inputs
goal_space: task        # task (p_goal) | joint (q_goal in the observation, joint-space reward)
log_every: 1000         # env steps between log lines
collect: episodes       # episodes: batches of whole episodes, then utd updates per transition | stream: lock-step auto-resetting envs, updates_per_step after each batched step (FastTD3 style)
updates_per_step: 1.0   # stream: gradient steps per batched env step (fractional: accumulated); utd = updates_per_step / envs
precision: fp32         # stream: auto | bf16 | fp32 (bf16: the losses' forward under autocast on AMX)
flush_every: 16         # stream: finished episodes enter the HER buffer every this many batched steps
eval_every: 0           # stream: frames between learning-curve evaluations (0: none)
eval_episodes: 100      # stream: goals per learning-curve point
keep_best: false        # stream: return (evaluate, export) the actor of the best learning-curve point instead of the last
eval_seed: 90000        # stream: goal seed of the learning curve (a training-side seed, not budget.eval_seeds)
checkpoint_every: 500000  # stream: frames between checkpoints (actor, agent, buffer) for resume
