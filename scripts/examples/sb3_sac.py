"""Stable-Baselines3 SAC on the Gymnasium interface (``docs/gymnasium.md``): a smoke-scale run.

    pip install -e '.[gym]'                 # stable-baselines3
    OMP_NUM_THREADS=1 taskset -c 1 python scripts/examples/sb3_sac.py               # 1000 steps
    OMP_NUM_THREADS=1 taskset -c 1 python scripts/examples/sb3_sac.py steps=3000

Trains SAC (SB3's defaults: MLP [256, 256], batch 256, one update per env step after
``learning_starts`` random steps) on ``gymnasium.make("hybridrl/HybridArm-v0", n=2,
task="raw")`` (``arm=n2``) for ``steps`` env steps (5 ms of plant time each; an episode is up to 500), then
runs the deterministic policy for ``eval_episodes`` episodes on fixed seeds and prints, per
episode, the start and final distance to the goal and how it ended.  A few thousand steps are a
test that the pieces fit, not a training budget: the project's policies come from DAgger on a
teacher (``scripts/train.py``); SAC + HER on the batched env took 2M frames at N = 1 and 10M
at N = 2 (``docs/results.md`` section 6).  One env step at batch 1 costs ~40 ms of CPU on a
Zen 1 core (torch's per-op dispatch in the plant step) and one SAC update ~35 ms, so 3000 steps
are ~5 min of CPU (``docs/gymnasium.md`` has the measured runs).

Progress goes to stdout every ``print_every`` steps; the last line is one JSON summary.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from types import SimpleNamespace

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, key, parse
from hybridrl.config import ConfigError, refuse_bad_input


@dataclass
class Keys:
    arm: str = arm("n2", ARMS_ANY)
    task: str = key(choices=("raw", "narrow", "widened"), default="raw")  # goal distribution
    steps: int = key(ge=1, default=1000)  # training env steps
    learning_starts: int = key(ge=0, default=500)  # random-action steps before the first update
    eval_episodes: int = key(ge=0, default=2)  # 500-step episodes at most
    seed: int = key(ge=0, default=0)
    threads: int = key(ge=1, default=1)  # torch threads
    print_every: int = key(ge=1, default=500)


def main(argv=None):
    cfg = parse("sb3_sac.py", Keys, argv, __doc__)
    if cfg is None:
        return
    args = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    import gymnasium
    import torch
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    import hybridrl.envs  # noqa: F401  (registers hybridrl/HybridArm-v0)
    from hybridrl.sysinfo import cpu_info, cpu_label

    torch.set_num_threads(args.threads)
    cpu = cpu_label(cpu_info())
    print(f"cpu: {cpu}; torch threads {torch.get_num_threads()}; "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}", flush=True)
    try:
        env = gymnasium.make("hybridrl/HybridArm-v0", n=args.n, task=args.task)
    except ValueError as err:  # the env's one-line message: bad input (exit 2)
        with refuse_bad_input("sb3_sac.py"):
            raise ConfigError(str(err)) from None
    print(f"obs {env.observation_space}, action {env.action_space}", flush=True)

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self.t0, self.returns, self.ends, self.ret = time.perf_counter(), [], [], 0.0

        def _on_step(self) -> bool:
            self.ret += float(self.locals["rewards"][0])
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                end = ("settled" if info["is_success"] else "collision" if info["collision"]
                       else "diverged" if info["diverged"] else "timeout")
                self.returns.append(self.ret)
                self.ends.append(end)
                self.ret = 0.0
            if self.num_timesteps % args.print_every == 0:
                last = self.returns[-3:]
                print(f"step {self.num_timesteps:6d}  {time.perf_counter() - self.t0:7.1f} s  "
                      f"episodes {len(self.returns)}  last returns "
                      f"{[round(r, 1) for r in last]}  ends {self.ends[-3:]}", flush=True)
            return True

    model = SAC("MlpPolicy", env, learning_starts=args.learning_starts, seed=args.seed,
                device="cpu", verbose=0)
    cb = Progress()
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=cb)
    train_s = time.perf_counter() - t0

    evals, t1 = [], time.perf_counter()
    for i in range(args.eval_episodes):
        obs, info = env.reset(seed=1000 + i)
        d0, ret, k = info["dist"], 0.0, 0
        while True:
            a, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(a)
            ret, k = ret + r, k + 1
            if term or trunc:
                break
        end = ("settled" if info["is_success"] else "collision" if info["collision"]
               else "diverged" if info["diverged"] else "timeout")
        evals.append({"seed": 1000 + i, "start_dist_mm": round(1e3 * d0, 1),
                      "final_dist_mm": round(1e3 * info["dist"], 1), "steps": k,
                      "return": round(ret, 1), "end": end})
        print(f"eval seed {1000 + i}: {evals[-1]}", flush=True)
    eval_s = time.perf_counter() - t1
    print(json.dumps({"steps": args.steps, "train_s": round(train_s, 1),
                      "train_steps_per_s": round(args.steps / train_s, 1),
                      "episodes": len(cb.returns), "train_ends": cb.ends,
                      "eval_s": round(eval_s, 1), "eval": evals,
                      "eval_settled": sum(e["end"] == "settled" for e in evals),
                      "cpu": cpu, "threads": torch.get_num_threads(),
                      "load_avg": [round(v, 2) for v in os.getloadavg()]}))


if __name__ == "__main__":
    run_main(main)
