# TD3+BC (TorchRL TD3BCLoss) on a schema dataset, e.g. a DAgger aggregate (hybridrl.algos.td3bc).
name: td3bc
dataset_in: null        # schema dataset (null: fresh teacher demos, all episodes)
updates: ${budget.td3bc_updates}
batch_size: 256
lr: 3.0e-4
gamma: 0.99
tau: 0.005
alpha: 2.5              # TD3+BC's lambda = alpha / mean|Q|
policy_noise: 0.2
noise_clip: 0.5
policy_delay: 2
critic_widths: [256, 256]
bc_target: executed     # executed (the dataset's action) | teacher (teacher_action as the action)
demo_keep: all
log_every: 500
obs_norm: actor         # actor: the critic applies the actor's input normalization (the dataset's statistics) | none: raw SI inputs to the critic
eval_every: 0           # updates between learning-curve evaluations (closed-loop success; 0: none)
eval_episodes: 100      # goals per learning-curve point
eval_seed: 90000        # goal seed of the learning curve (training-side)
precision: fp32         # auto | bf16 | fp32: the losses' forward under bf16 autocast (AMX) or float32
