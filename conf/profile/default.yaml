# @package budget
# Whole N = 2 pipeline (demos, BC, two DAgger rounds, evaluation, export) in < 15 min on 2 cores
# (measured 4 min 47 s with the MPC teacher at load ~5; labels and demos dominate).
name: default
demo_episodes: 384        # teacher episodes (settled ones kept; paper 3400)
demo_max_steps: null       # episode budget of the demonstrations (null: env.max_steps)
dagger_rounds: 2          # DAgger rounds after BC
dagger_episodes: 200      # student episodes per round (paper 1000)
label_stride: 4           # label every 4th visited state (an MPC label is a fresh QP solve, 2-30 ms here)
epochs: 30                # fit epochs (paper: up to 100)
round_eval_episodes: 100  # held-out rollouts per round (stopping rule)
eval_episodes: 200        # final evaluation episodes per seed (paper 500)
eval_seeds: [1000]        # evaluation seeds (paper: 1000 and 2000)
eval_batch: null          # envs stepped at once in evaluation (null: all)
rollout_batch: 256        # envs stepped at once in training rollouts
sac_frames: 20000         # env steps of SAC + HER / fine-tuning
td3bc_updates: 2000       # gradient steps of TD3+BC
