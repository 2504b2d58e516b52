# One training run: `python scripts/train.py algo=dagger` (groups below, any field overridable).
# Shapes (observation and action widths) come from the env, never from here.
defaults:
  - _self_
  - algo: dagger       # bc | dagger | sac_her | sac_finetune | td3bc
  - arm: n2            # n1 | n2 | n3 (presets(N); sets the student's default widths)
  - task: raw          # raw | narrow | widened (goal distribution)
  - teacher: mpc       # mpc | lqr (lqr: a cheap teacher for smoke tests)
  - profile: default   # default (whole N=2 pipeline in < 15 min on 2 cores) | paper (paper budgets)

seed: 0                # training seed: goal draws, initialization, shuffling (eval seeds: budget.eval_seeds)
run_dir: null          # run directory; null: Hydra's output directory
resume: false          # continue the run in run_dir from its last completed round or epoch
progress: true         # tqdm progress bars (stderr)
threads: 1             # torch intra-op threads in the main process (null: torch default; labeller workers use 1 each)

student:               # the SAC-style actor (hybridrl.policy.StudentActor)
  widths: [256, 256]   # hidden widths, one per layer (paper: [256, 256] at N=2, [1024]*3 at N=3)
  encode: none         # none | sincos: (sin theta, cos theta) of the joint angles inside the network
  activation: relu     # relu | tanh | elu
  goal_error: false    # append p_goal - p_ee and tanh((p_goal - p_ee) / 20 mm) to the input

fit:                   # supervised fitting (BC, every DAgger round)
  lr: 1.0e-3           # Adam learning rate (paper 1e-3)
  lr_schedule: cosine  # cosine (decay to lr_min over the fit, per step) | constant (the paper)
  lr_min: 1.0e-5       # final rate of the cosine schedule
  batch_size: 2048     # paper 2048
  epochs: ${budget.epochs}   # paper: up to 100
  target_clip: 0.999   # targets clipped to +-0.999 (pressure labels at the vent rail)
  w_h: 6.0             # hold-phase weight: samples within 10 mm weigh 1 + w_h (paper: 6 at N=3)
  val_frac: 0.1        # fraction of episodes held out for validation MSE
  select: last         # checkpoint selection: last | val_mse (the paper) | success (held-out rollouts)
  device: auto         # auto (CUDA when present) | cpu | cuda
  precision: auto      # auto (bf16 where the CPU has AMX / AVX512-BF16, else fp32) | bf16 | fp32 (autocast; weights, exports, evaluation fp32)
  threads: null        # torch threads during a fit (null: every core; the labeller pool idles meanwhile)
  warm_start: true     # DAgger: start each round's fit from the previous round's student (false: from scratch, the paper)
  tube_radius: 0.0     # > 0: tube augmentation, neighbours dx ~ N(0, (r sigma)^2) labelled a + J dx (needs algo.label_jacobian=true)
  tube_weight: 1.0     # weight of the neighbours' loss against the labelled states'
  select_every: 5      # epochs between held-out rollouts when select=success
  select_episodes: 100 # held-out rollouts per selection (paper: 100)

env:                   # observation options of the goal env (HybridArmEnv)
  obs_pressure: false  # append P / P_max (the paper's model-free variant)
  obs_sincos: false    # the env encodes (sin, cos) itself (else use student.encode)
  pressure_model: dynamic  # dynamic | ideal (RQ6 rigid-plant ablation: P = P_cmd, no pressure dynamics)
  max_steps: 500       # episode budget of training rollouts and evaluation (protocol: 500; smaller only for smoke tests)
  history: 1          # frames in the observation: H - 1 past [x_slow, action] frames follow it (1: none)
  history_stride: 1   # steps between those frames (lags s, 2s, .., (H-1)s)
  history_actions: true  # frames carry the applied action (false: states only, no copycat shortcut)
  compile_plant: false # step the plant with torch.compile (plant.integrate.compiled_step: faster at large batch, see docs/results.md section 1; the first step per batch size compiles, 15-60 s)
  train_plants: [nominal]  # plants of the training rollouts, cycled per batch (nominal | massX | payloadX); the teacher stays nominal

labeller:              # hybridrl.teachers.labeller.Labeller
  backend: local       # serial | local | ray
  workers: null        # null: the machine's CPU count
  chunk_size: 256      # states per task

eval:
  teacher: true        # evaluate the teacher on the same goals as the student (final evaluation)
  final: true          # run the final evaluation at budget.eval_seeds
  export: true         # export torch.export (.pt2) + ONNX to run_dir/export

hydra:
  run:
    dir: outputs/${algo.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
