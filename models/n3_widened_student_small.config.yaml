seed: 1
run_dir: ../runs/n3w_small
resume: true
progress: true
threads: 1
student:
  widths:
  - 512
  - 512
  - 512
  encode: sincos
  activation: relu
  goal_error: false
fit:
  lr: 0.001
  lr_schedule: cosine
  lr_min: 1.0e-05
  batch_size: 2048
  epochs: 100
  target_clip: 0.999
  w_h: 6.0
  val_frac: 0.1
  select: last
  device: auto
  precision: auto
  threads: null
  warm_start: true
  tube_radius: 0.0
  tube_weight: 1.0
  select_every: 5
  select_episodes: 100
env:
  obs_pressure: false
  obs_sincos: false
  pressure_model: dynamic
  max_steps: 500
  history: 1
  history_stride: 1
  history_actions: true
  train_plants:
  - nominal
labeller:
  backend: local
  workers: null
  chunk_size: 256
eval:
  teacher: false
  final: true
  export: true
algo:
  name: bc
  dataset_in: ../runs/n3w_s1/data/round_0
  demo_keep: all
  demo_labels: fresh
  label_jacobian: false
  demo_noise: 0.3
arm:
  'n': 3
task:
  name: widened
  sampler: widened
teacher:
  name: mpc
  supported_n:
  - 1
  - 2
  - 3
  canon: null
  ik_starts: yaw
  estimator: false
  gate_radius: 0.03
  hysteresis_comp: false
  horizon: 25
budget:
  name: paper
  demo_episodes: 3400
  demo_max_steps: 200
  dagger_rounds: 2
  dagger_episodes: 1000
  label_stride: 1
  epochs: 100
  round_eval_episodes: 500
  eval_episodes: 500
  eval_seeds:
  - 1000
  - 2000
  eval_batch: 500
  rollout_batch: 500
  sac_frames: 2000000
  td3bc_updates: 200000
