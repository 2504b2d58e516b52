seed: 0
run_dir: ../runs/rq6_n1_rigid_norm
resume: false
progress: true
threads: 1
student:
  widths:
  - 256
  - 256
  encode: none
  activation: relu
  goal_error: false
fit:
  lr: 0.001
  lr_schedule: cosine
  lr_min: 1.0e-05
  batch_size: 2048
  epochs: 60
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
  pressure_model: ideal
  max_steps: 500
  history: 1
  history_stride: 1
  history_actions: true
  compile_plant: true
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
  name: sac_her
  frames: 2000000
  envs: 256
  init_random_frames: 2000
  batch_size: 4096
  utd: 0.25
  lr: 0.0003
  gamma: 0.99
  tau: 0.005
  alpha_init: 0.2
  critic_widths:
  - 256
  - 256
  buffer_size: 1000000
  her_ratio: 0.8
  her_strategy: future
  her_settle: exact
  obs_norm: task
  goal_space: task
  log_every: 50000
  collect: stream
  updates_per_step: 1
  precision: auto
  flush_every: 16
  eval_every: 250000
  eval_episodes: 200
  keep_best: true
  eval_seed: 90000
  checkpoint_every: 1000000
arm:
  'n': 1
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
  ik_starts: yaw
  estimator: false
  gate_radius: 0.03
  hysteresis_comp: false
  horizon: 25
budget:
  name: default
  demo_episodes: 1500
  demo_max_steps: 200
  dagger_rounds: 1
  dagger_episodes: 300
  label_stride: 2
  epochs: 60
  round_eval_episodes: 200
  eval_episodes: 500
  eval_seeds:
  - 1000
  - 2000
  eval_batch: null
  rollout_batch: 500
  sac_frames: 2000000
  td3bc_updates: 2000
