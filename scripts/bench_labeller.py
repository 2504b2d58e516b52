"""Labeller pool throughput (labels/s) with the MPC teacher, serial and with 1 and 2 workers.

States come from teacher rollouts on seeded goals (the distribution DAgger labels), grouped
by goal as DAgger's are.  Before the timed call every worker is started and has the goals'
QPs set up (``Labeller.start`` with one row per goal), so the figure is the steady-state
labelling rate (what the fresh-solve demonstrator and repeated DAgger labels see); the
per-goal linearization and setup (about 0.1 s per goal and worker) is not in it.

Reported per backend: labels/s (wall), labels per CPU-second of the workers' own thread time
(what one core gives when the worker has it to itself), and the 1-minute load average before
and after.  One JSON line.

    OMP_NUM_THREADS=1 python scripts/bench_labeller.py arm=n3 states=2000
    python scripts/bench_labeller.py backends=[serial,local2] pin=false
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import torch

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, key, parse
from hybridrl.envs import HybridArmEnv
from hybridrl.plant import presets
from hybridrl.sysinfo import cpu_info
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


def _backends(v) -> str | None:
    for spec in v:
        if not (spec in ("serial", "ray") or (spec.startswith("local") and spec[5:].isdigit()
                                               and int(spec[5:]) >= 1)):
            return f"{spec!r}; allowed: serial, ray, localK (K workers, e.g. local2)"
    return None


@dataclass
class Keys:
    arm: str = arm("n2", ARMS_ANY)
    states: int = key(ge=1, default=2000)
    seed: int = key(ge=0, default=0)
    backends: list[str] = key(length=(1, None), check=_backends,
                              default=["serial", "local1", "local2"],
                              allowed="a non-empty list of serial, ray, localK")
    pin: bool = key(default=True)  # false: local workers not pinned to CPUs


def main(argv=None):
    cfg = parse("bench_labeller.py", Keys, argv, __doc__)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]), no_pin=not cfg["pin"])
    torch.set_num_threads(1)
    p = presets(a.n)
    x, qg = states(p, a.states, a.seed)
    fac = TeacherFactory(p.to_dict(), {"name": "mpc"})
    out = {"n": a.n, "states": len(x), "cpus": os.cpu_count(), "cpu": cpu_info(),
           "load_avg_1min": os.getloadavg()[0]}
    _, first = np.unique(qg, axis=0, return_index=True)  # one row per goal
    out["goals"] = len(first)
    out["pinned"] = not a.no_pin
    ref = None
    for spec in a.backends:
        backend = "local" if spec.startswith("local") else spec
        workers = int(spec[5:]) if spec.startswith("local") else (2 if spec == "ray" else 1)
        with Labeller(fac, backend=backend, workers=workers, chunk_size=250,
                      pin=not a.no_pin) as lab:
            lab.start(x[first], qg[first])  # every worker started, every goal set up in each
            load0 = os.getloadavg()[0]
            r = lab.label(x, qg)
            load1 = os.getloadavg()[0]
        key = spec
        out[f"labels_per_s_{key}"] = round(r.labels_per_s, 1)
        out[f"labels_per_cpu_s_{key}"] = round(r.labels_per_cpu_s, 1)
        out[f"seconds_{key}"] = round(r.seconds, 3)
        out[f"cpu_seconds_{key}"] = round(r.cpu_seconds, 3)
        out[f"load_avg_1min_{key}"] = [round(load0, 2), round(load1, 2)]
        out[f"failed_{key}"] = r.n_failed
        if ref is None:
            ref = r.action
        out[f"max_diff_vs_first_{key}"] = float(np.abs(r.action - ref).max())
        print(f"{key}: {r.labels_per_s:.0f} labels/s, {r.labels_per_cpu_s:.0f} per CPU-second",
              file=sys.stderr)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    run_main(main)
