seed: 0
run_dir: /tmp/runs/n3_relabel
resume: false
progress: true
threads: 1
student:
  widths:
  - 1024
  - 1024
  - 1024
  encode: sincos
  activation: relu
  goal_error: false
fit:
  lr: 0.001
  lr_schedule: cosine
  lr_min: 1.0e-05
  batch_size: 2048
  epochs: 20
  target_clip: 0.999
  w_h: 6.0
  val_frac: 0.1
  select: last
  select_every: 5
  select_episodes: 100
env:
  obs_pressure: false
  obs_sincos: false
  pressure_model: dynamic
  max_steps: 500
labeller:
  backend: local
  workers: null
  chunk_size: 256
eval:
  teacher: false
  final: true
  export: true
algo:
  name: dagger
  rounds: 3
  label_stride: 2
  beta: 0.0
  stop_on_plateau: true
  hard_region: null
  hard_region_rounds: null
  dataset_in: /tmp/runs/n3_widened/data/round_0
  demo_keep: settled
  demo_labels: relabel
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
  name: default
  demo_episodes: 384
  dagger_rounds: 3
  dagger_episodes: 300
  label_stride: 2
  epochs: 20
  round_eval_episodes: 100
  eval_episodes: 200
  eval_seeds:
  - 1000
  - 2000
  eval_batch: null
  rollout_batch: 300
  sac_frames: 20000
  td3bc_updates: 2000
