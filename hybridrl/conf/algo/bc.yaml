# Behavior cloning on settled teacher rollouts (hybridrl.algos.bc).
name: bc
dataset_in: null        # a schema dataset to fit instead of fresh demos (e.g. another run's data/round_0)
demo_keep: all          # settled | all: which demonstration episodes to keep (all: every fresh label is a teacher solve, settled or not)
demo_labels: fresh      # relabel (fresh teacher solves at the demo states) | executed (the held closed-loop commands) | fresh (the fresh-solve demonstrator: one solve per state on the labeller pool, its action is the label)
label_jacobian: false   # every fresh label also carries d action / d x_slow (the KKT sensitivity; fit.tube_radius uses it)
demo_noise: 0.3         # fresh only: DART noise, largest per-episode std of the executed action (normalized units); labels stay clean
