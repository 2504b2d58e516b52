# Behavior cloning on settled teacher rollouts (hybridrl.algos.bc).
name: bc
dataset_in: null        # a schema dataset to fit instead of fresh demos (e.g. another run's data/round_0)
demo_keep: settled      # settled | all: which teacher episodes to keep
demo_labels: relabel    # relabel (fresh teacher solves at the demo states) | executed (the held closed-loop commands)
