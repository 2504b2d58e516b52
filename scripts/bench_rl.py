"""SAC + HER training throughput: frames/s and gradient updates/s of the real training loop.

    python scripts/bench_rl.py                                  # N = 2, the defaults below
    python scripts/bench_rl.py envs=2048 updates_per_step=2 threads=2

Runs ``hybridrl.algos.sac_her.train_stream`` (``algo.collect=stream``: lock-step auto-resetting
envs on the compiled plant, whole episodes into TorchRL's ``HERReplayBuffer``, large-batch
updates) for ``frames`` frames in a temporary run directory, and reads its log windows
(``algo.log_every`` frames each).  The steady-state figures are the medians of the windows after
updates started (the first windows hold the plant's compilation and the buffer's filling: with
B envs the first episodes end after up to ``env.max_steps`` steps); the whole run's totals
(compilation included) are given beside them.  Prints one JSON line with ``frames_per_s``,
``updates_per_s``, ``utd`` (gradient updates per frame), ``samples_per_frame`` (utd x batch),
the settings, the process CPU time per wall second and the load average.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from types import SimpleNamespace

from hybridrl.cli import run_main
from hybridrl.cli.args import arm, arm_n, key, parse


@dataclass
class Keys:
    arm: str = arm("n2")
    envs: int = key(ge=1, default=1024)  # envs stepped in lock-step
    batch: int = key(ge=1, default=4096)  # transitions per gradient update
    # gradient updates per batched env step (utd = this / envs)
    updates_per_step: float = key(gt=0, default=1.0)
    precision: str = key(choices=("auto", "bf16", "fp32"), default="auto")
    frames: int = key(ge=1, default=1_000_000)  # frames of the timed run
    threads: int = key(ge=1, default=1)  # torch threads
    max_steps: int = key(ge=1, default=500)  # episode budget (protocol: 500)
    log_every: int = key(ge=1, default=50_000)  # frames per log window


def main(argv=None) -> int:
    cfg = parse("bench_rl.py", Keys, argv, __doc__)
    if cfg is None:
        return 0
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))

    from hybridrl.config import compose
    from hybridrl.sysinfo import cpu_info

    from hybridrl.pipeline import CONF, run_pipeline

    with tempfile.TemporaryDirectory(prefix="bench_rl_") as tmp:
        overrides = [
            "algo=sac_her", f"arm=n{a.n}", "algo.collect=stream", f"algo.envs={a.envs}",
            f"algo.batch_size={a.batch}", f"algo.updates_per_step={a.updates_per_step}",
            f"algo.precision={a.precision}", f"budget.sac_frames={a.frames}",
            f"algo.log_every={a.log_every}", "algo.eval_every=0", "algo.checkpoint_every=0",
            "algo.init_random_frames=0", f"env.max_steps={a.max_steps}", "env.compile_plant=true",
            "eval.final=false", "eval.export=false", "eval.teacher=false",
            f"threads={a.threads}", f"run_dir={tmp}", "progress=true"]
        cfg = compose(CONF, overrides)
        load0 = [round(v, 2) for v in os.getloadavg()]
        t0, c0 = time.perf_counter(), time.process_time()
        summary = run_pipeline(cfg, tmp)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    tr = summary["training"]
    # the log windows after updates started (training.history)
    hist = [h for h in tr.get("history", []) if h.get("updates_per_s", 0) > 0]
    out = {"n": a.n, "envs": a.envs, "batch": a.batch, "updates_per_step": a.updates_per_step,
           "precision": tr["precision"], "threads": a.threads, "frames": tr["frames"],
           "windows_steady": len(hist), "cpu": cpu_info()}
    if hist:
        fps = statistics.median(h["frames_per_s"] for h in hist)
        ups = statistics.median(h["updates_per_s"] for h in hist)
        out.update(frames_per_s=round(fps, 1), updates_per_s=round(ups, 2),
                   utd=round(ups / fps, 6), samples_per_frame=round(ups / fps * a.batch, 3))
    out.update(total_frames_per_s=round(tr["frames_per_s"], 1),
               total_updates_per_s=round(tr["updates_per_s"], 2), total_utd=round(tr["utd"], 6),
               wall_s=round(wall, 1), cpu_per_wall=round(cpu / wall, 3),
               load_avg_start=load0, load_avg_end=[round(v, 2) for v in os.getloadavg()])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    run_main(main)
