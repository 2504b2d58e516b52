# SAC fine-tuning of a cloned actor (hybridrl.algos.sac_finetune).
name: sac_finetune
actor_in: null          # the cloned actor: a student checkpoint (.pt) or an exported .onnx (null: fit BC on dataset_in or fresh demos first)
dataset_in: null        # schema dataset to seed the replay buffer (e.g. a DAgger aggregate)
init_log_std: -3.0      # log sigma of the cloned actor's exploration noise (null: keep the head as cloned)
warmup_updates: 500     # critic-only updates with the actor frozen
frames: ${budget.sac_frames}
envs: 16
batch_size: 256
utd: 0.25
lr: 3.0e-4
gamma: 0.99
tau: 0.005
alpha_init: 0.01
critic_widths: [256, 256]
buffer_size: 1000000
dwell_bonus: 0.0        # training-only reward bonus per step inside 10 mm
demo_keep: settled
log_every: 1000
obs_norm: actor         # actor: the critic applies the cloned actor's own input normalization (from its BC fit) | none: raw SI inputs to the critic
collect: episodes       # episodes | stream: lock-step auto-resetting envs with updates_per_step updates after each batched step (as in sac_her)
updates_per_step: 1.0   # stream: gradient steps per batched env step
precision: fp32         # stream: auto | bf16 | fp32
flush_every: 16         # stream: finished episodes enter the buffer every this many batched steps
eval_every: 0           # stream: frames between learning-curve evaluations (0: none); the first point is the cloned actor
eval_episodes: 100      # stream: goals per learning-curve point
keep_best: false        # stream: return the actor of the best curve point (for fine-tuning that can be the cloned actor itself, so off by default)
eval_seed: 90000        # stream: goal seed of the learning curve (training-side)
checkpoint_every: 500000  # stream: frames between checkpoints for resume
