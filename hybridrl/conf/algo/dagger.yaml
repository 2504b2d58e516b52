# DAgger, Algorithm 1 (hybridrl.algos.dagger).  Round 0 is BC.
name: dagger
rounds: ${budget.dagger_rounds}   # K
label_stride: ${budget.label_stride}  # label every k-th visited state (paper: 1, every state)
beta: 0.0               # teacher mixing probability per step in rounds >= 1 (number or per-round list)
stop_on_plateau: true   # stop when held-out settled success did not improve
hard_region: null       # e.g. {reach_max: 0.317, bend_min: 0.6, combine: any} (reach m, bend/yaw rad)
hard_region_rounds: null  # rounds that use hard_region (null: every round)
dataset_in: null        # seed round 0 with a schema dataset (e.g. a BC run's data/round_0)
demo_keep: all          # settled | all: which demonstration episodes to keep (all: every fresh label is a teacher solve, settled or not)
demo_labels: fresh      # relabel (fresh teacher solves at the demo states) | executed (the held closed-loop commands) | fresh (the fresh-solve demonstrator: one solve per state on the labeller pool, its action is the label)
label_jacobian: false   # every fresh label also carries d action / d x_slow (the KKT sensitivity; fit.tube_radius uses it)
demo_noise: 0.3         # fresh only: DART noise, largest per-episode std of the executed action (normalized units); labels stay clean
