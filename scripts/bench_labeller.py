"""Labeller pool throughput (labels/s) with the MPC teacher, serial and with 1 and 2 workers.

States come from teacher rollouts on seeded goals (the distribution DAgger labels), grouped
by goal as DAgger's are.  One JSON line.

    python scripts/bench_labeller.py --n 2 --states 2000
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.plant import presets
from hybridrl.teachers.goal_teacher import TeacherFactory, make_teacher_policy
from hybridrl.teachers.labeller import Labeller


def states(p, n_states: int, seed: int):
    """Visited states and canonical goals of teacher rollouts: (x [M, 6N], q_goal [M, 2N]).

    Episodes of 250 steps (a DAgger round labels whole episodes, so a goal's QP setup is shared
    by a few hundred states)."""
    B = max(1, n_states // 250)
    env = HybridArmEnv(p, batch_size=B, seed=seed)
    pol = make_teacher_policy(p, {"name": "mpc"}, "raw")
    td = env.reset()
    pol.reset(td)
    xs, qs = [], []
    steps = max(1, n_states // B)
    for _ in range(steps):
        td.set("action", pol.act(td))
        td = env.step(td).get("next")
        xs.append(td.get("state").double().numpy())
        qs.append(pol.q_goal.numpy())
    return np.concatenate(xs)[:n_states], np.concatenate(qs)[:n_states]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=2)
    ap.add_argument("--states", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backends", default="serial,local1,local2")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    p = presets(a.n)
    x, qg = states(p, a.states, a.seed)
    fac = TeacherFactory(p.to_dict(), {"name": "mpc"})
    out = {"n": a.n, "states": len(x), "cpus": os.cpu_count(),
           "load_avg_1min": os.getloadavg()[0]}
    ref = None
    for spec in a.backends.split(","):
        backend = "local" if spec.startswith("local") else spec
        workers = int(spec[5:]) if spec.startswith("local") else (2 if spec == "ray" else 1)
        with Labeller(fac, backend=backend, workers=workers, chunk_size=250) as lab:
            lab.label(x[:50], qg[:50])  # warm-up: worker start and first QP setups
            r = lab.label(x, qg)
        key = spec
        out[f"labels_per_s_{key}"] = round(r.labels_per_s, 1)
        out[f"failed_{key}"] = r.n_failed
        if ref is None:
            ref = r.action
        out[f"max_diff_vs_first_{key}"] = float(np.abs(r.action - ref).max())
        print(f"{key}: {r.labels_per_s:.0f} labels/s", file=sys.stderr)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
