# @package budget
# The paper's budgets (N = 2: 3,200 settled demos, 1,000 episodes per round, 100 epochs,
# 500 episodes at two evaluation seeds).
name: paper
demo_episodes: 3400
demo_max_steps: 200        # episode budget of the demonstrations (null: env.max_steps; the teacher settles in ~80 steps)
dagger_rounds: 2
dagger_episodes: 1000
label_stride: 1
epochs: 100
round_eval_episodes: 500
eval_episodes: 500
eval_seeds: [1000, 2000]
eval_batch: 500
rollout_batch: 500
sac_frames: 2000000
td3bc_updates: 200000
