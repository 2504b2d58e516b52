# SAC fine-tuning of a cloned actor (hybridrl.algos.sac_finetune).
name: sac_finetune
actor_in: null          # checkpoint of the cloned actor (null: fit BC on dataset_in or fresh demos first)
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
