seed: 0
run_dir: /tmp/runs/n2_medium
resume: false
progress: true
threads: 1
student:
  widths:
  - 256
  - 256
  encode: none
  activation: relu
fit:
  lr: 0.001
  batch_size: 2048
  epochs: 60
  target_clip: 0.999
  w_h: 0.0
  val_frac: 0.1
  select: val_mse
  select_every: 5
  select_episodes: 100
env:
  obs_pressure: false
  obs_sincos: false
  max_steps: 500
labeller:
  backend: local
  workers: null
  chunk_size: 256
eval:
  teacher: true
  final: true
  export: true
algo:
  name: dagger
  rounds: 3
  label_stride: 1
  beta: 0.0
  stop_on_plateau: true
  hard_region: null
  hard_region_rounds: null
  dataset_in: null
  demo_keep: settled
arm:
  'n': 2
task:
  name: raw
  sampler: raw
teacher:
  name: mpc
  supported_n:
  - 1
  - 2
  - 3
  canon: null
  estimator: false
  gate_radius: 0.03
  hysteresis_comp: false
  horizon: 25
budget:
  name: default
  demo_episodes: 1500
  dagger_rounds: 3
  dagger_episodes: 500
  label_stride: 1
  epochs: 60
  round_eval_episodes: 200
  eval_episodes: 500
  eval_seeds:
  - 1000
  - 2000
  eval_batch: null
  rollout_batch: 256
  sac_frames: 20000
  td3bc_updates: 2000
