# @package budget
# Whole N = 2 pipeline (fresh-solve DART demonstrations, BC, one DAgger round, evaluation of
# student and teacher, export) in < 15 min on 2 cores from an empty run directory; the labels
# dominate (docs/results.md section 4 has the measured wall time).
name: default
demo_episodes: 1500       # demonstration episodes (paper 3400)
demo_max_steps: 200        # episode budget of the demonstrations (null: env.max_steps; the teacher settles in ~80 steps)
dagger_rounds: 1          # DAgger rounds after BC
dagger_episodes: 300      # student episodes per round (paper 1000)
label_stride: 2           # label every 2nd visited state (an MPC label is a fresh QP solve, ~1-2 ms)
epochs: 60                # fit epochs (paper: up to 100)
round_eval_episodes: 200  # held-out rollouts per round (stopping rule)
eval_episodes: 200        # final evaluation episodes per seed (paper 500)
eval_seeds: [1000]        # evaluation seeds (paper: 1000 and 2000)
eval_batch: null          # envs stepped at once in evaluation (null: all)
rollout_batch: 500        # envs stepped at once in training rollouts
sac_frames: 20000         # env steps of SAC + HER / fine-tuning
td3bc_updates: 2000       # gradient steps of TD3+BC
