"""Fit throughput of the student (samples/s) for each precision and thread count, in one run.

    python scripts/bench_fit.py                        # N = 3 student, [1024] x 3, batch 4096
    python scripts/bench_fit.py arm=n2 widths=[512,512] batch=2048
    python scripts/bench_fit.py threads=[2] precisions=[fp32]

Times ``hybridrl.algos.fitting.train_step`` (the fit's own Adam step on the weighted MSE of
tanh(mu)) on random observations and targets of the env's widths (the cost of a step does not
depend on the values).  Every (precision, threads) cell is timed in ``repeats`` interleaved
rounds (ABAB..., so that a change of load on this shared machine hits every cell alike) and the
median round is reported, with the process CPU time per sample (CPU time / wall time tells how
many cores really worked).  Prints one JSON line: ``<precision>_<threads>t_samples_per_s`` for
every cell, ``fp32_samples_per_s`` / ``bf16_samples_per_s`` (each at the most threads) and the
ratio ``bf16_over_fp32`` between them.
"""

from __future__ import annotations

import json
import os
import statistics
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, key, parse


def _precisions(v) -> str | None:
    bad = [x for x in v or () if x not in ("fp32", "bf16")]
    return f"{bad[0]!r}; allowed: fp32, bf16" if bad else None


@dataclass
class Keys:
    arm: str = arm("n3", ARMS_ANY)  # segments N (obs 4N + 6, action 2N)
    widths: list[int] = key(length=(1, None), ge=1, default=[1024, 1024, 1024])
    encode: str = key(choices=("none", "sincos"), default="sincos")
    batch: int = key(ge=1, default=4096)
    steps: int = key(ge=1, default=20)  # timed Adam steps per cell and round
    repeats: int = key(ge=1, default=3)  # interleaved rounds per cell
    # the thread counts timed (a list: one cell each)
    threads: Optional[list[int]] = key(length=(1, None), ge=1, null="1 and every core",
                                       default=None)
    precisions: Optional[list[str]] = key(length=(1, None), check=_precisions,
                                          null="fp32, and bf16 where the CPU has it natively",
                                          allowed="a non-empty list of fp32, bf16", default=None)


def main(argv=None) -> int:
    cfg = parse("bench_fit.py", Keys, argv, __doc__)
    if cfg is None:
        return 0
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))

    import torch

    from hybridrl.algos.fitting import cpu_has_bf16, fit_threads, train_step
    from hybridrl.policy import StudentActor
    from hybridrl.sysinfo import cpu_info

    cores = os.cpu_count() or 1
    threads = sorted(set(a.threads or [1, cores]))
    precs = a.precisions or (["fp32", "bf16"] if cpu_has_bf16() else ["fp32"])
    dev = torch.device("cpu")
    obs_dim, act = 4 * a.n + 6, 2 * a.n
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(a.batch, obs_dim, generator=g)
    target = torch.rand(a.batch, act, generator=g) * 2 - 1
    w = torch.ones(a.batch)
    cells = [(p, t) for p in precs for t in threads]
    models = {}
    for c in cells:
        torch.manual_seed(0)
        m = StudentActor(obs_dim, a.n, a.widths, a.encode)
        models[c] = (m, torch.optim.Adam(m.parameters(), lr=1e-4))
    wall = {c: [] for c in cells}
    cpu = {c: [] for c in cells}
    for r in range(a.repeats + 1):  # round 0 warms up every cell (oneDNN kernels, allocator)
        for c in cells:
            m, opt = models[c]
            with fit_threads(c[1]):
                t0, c0 = time.perf_counter(), time.process_time()
                for _ in range(a.steps if r else 3):
                    train_step(m, opt, obs, target, w, c[0], dev)
                t1, c1 = time.perf_counter(), time.process_time()
            if r:
                wall[c].append(t1 - t0)
                cpu[c].append(c1 - c0)
    out = {"n": a.n, "widths": a.widths, "encode": a.encode, "batch": a.batch,
           "steps": a.steps, "repeats": a.repeats, "cores": cores,
           "torch": torch.__version__, "cpu_bf16": cpu_has_bf16(), "cpu": cpu_info()}
    n_samples = a.steps * a.batch
    for (p, t) in cells:
        k = f"{p}_{t}t"
        wm = statistics.median(wall[(p, t)])
        out[f"{k}_samples_per_s"] = n_samples / wm
        out[f"{k}_cpu_over_wall"] = statistics.median(cpu[(p, t)]) / wm
    tmax = threads[-1]
    for p in precs:
        out[f"{p}_samples_per_s"] = out[f"{p}_{tmax}t_samples_per_s"]
    if "bf16" in precs and "fp32" in precs:
        out["bf16_over_fp32"] = out["bf16_samples_per_s"] / out["fp32_samples_per_s"]
        out["bf16_over_fp32_1t"] = (out["bf16_1t_samples_per_s"] / out["fp32_1t_samples_per_s"]
                                    if 1 in threads else None)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    run_main(main)
