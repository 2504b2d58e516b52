"""Teacher figures of issue 4 (paper, "The Teacher's Ceiling at Three Segments"):

* goal admission of the narrow and widened N = 3 tasks (IK rejections, no holdable posture);
* the MPC teacher's settled success, collisions and steps on N = 2 raw goals and on the N = 3
  narrow and widened tasks, at the evaluation seeds, with Wilson intervals;
* the N = 3 failure analysis: outcomes, longest in-tolerance streak of the timeouts, collisions
  by pair type, and the holding pressure (fraction of P_max) of failures vs successes.

    python scripts/experiments/teacher_eval.py episodes=500 seeds=[1000,2000]
    python scripts/experiments/teacher_eval.py cases=[n3:widened,n3:narrow] out=teacher.json

``cases``: ARM:TASK pairs; ``out``: a JSON rewritten after every evaluation (partial runs keep
what finished); ``table``: a markdown file for the table.  A committed file is replaced only
with ``overwrite=true``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, key, parse, refuse_committed, seeds
from hybridrl.envs.goals import GOAL_SAMPLERS, admission_rates
from hybridrl.eval.protocol import COLLISION, SETTLED, TIMEOUT, evaluate, pooled
from hybridrl.plant import presets
from hybridrl.plant.linearize import holding_inputs
from hybridrl.teachers.goal_teacher import canonicalize, default_canon, make_teacher_policy

PAPER = {("n2", "raw"): "91.4 % (demo goals) / 95.0 % (student goals), 0 coll.",
         ("n3", "narrow"): "90.1 %, 0.9 % coll.", ("n3", "widened"): "99.7 % (300 goals), 0 coll."}


def failure_analysis(p, rec, task):
    o = rec["outcome"]
    q, _ = canonicalize(p, torch.as_tensor(rec["p_goal"]), default_canon(task))
    P0 = holding_inputs(p, q)[1].max(-1).values.numpy() / p.P_max
    out = {"outcomes": {"settled": int((o == SETTLED).sum()), "timeout": int((o == TIMEOUT).sum()),
                        "collision": int((o == COLLISION).sum())},
           "timeout_max_streak": int(rec["max_streak"][o == TIMEOUT].max()) if (o == TIMEOUT).any() else None,
           "timeouts_entering_10mm": int((rec["min_dist"][o == TIMEOUT] < 0.010).sum()),
           "collisions_non_adjacent": int((rec["non_adjacent"] & (o == COLLISION)).sum()),
           "collisions_adjacent": int((rec["adjacent"] & (o == COLLISION)).sum()),
           "median_hold_pressure_frac_success": float(np.median(P0[o == SETTLED])) if (o == SETTLED).any() else None,
           "median_hold_pressure_frac_failure": float(np.median(P0[o != SETTLED])) if (o != SETTLED).any() else None}
    return out


CASES = tuple(f"{arm}:{task}" for arm, task in PAPER)


def _cases(v) -> str | None:
    bad = [c for c in v if c not in CASES]
    return f"{bad[0]!r}; allowed: {', '.join(CASES)}" if bad else None


@dataclass
class Keys:
    episodes: int = key(ge=1, default=500)
    seeds: list[int] = seeds()
    cases: list[str] = key(length=(1, None), check=_cases, default=list(CASES),
                           allowed=f"a non-empty list of {', '.join(CASES)}")
    admission_draws: int = key(ge=1, default=400)
    table: Optional[str] = key(check=creatable, null="no file", default=None)
    out: Optional[str] = key(check=creatable, null="no file", default=None)
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    refuse_committed(a, "out", a["out"])
    refuse_committed(a, "table", a["table"])


def main(argv=None):
    cfg = parse("teacher_eval.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg)
    torch.set_num_threads(1)
    out = {"admission_n3": admission_rates(presets(3), a.admission_draws, seed=0), "cases": []}
    lines = ["| Arm | Task | Seed | Success | 95 % CI | Coll. | Steps | Paper |", "|---|---|---|---|---|---|---|---|"]
    for case in a.cases:
        arm, task = case.split(":")
        p = presets(int(arm[1:]))
        results = []
        for seed in a.seeds:
            pol = make_teacher_policy(p, {"name": "mpc"}, task)
            with tqdm(total=a.episodes * 500, desc=f"{arm} {task} seed {seed}", file=sys.stderr,
                      mininterval=5) as bar:
                r = evaluate(pol, p, episodes=a.episodes, seed=seed,
                             goal_sampler=GOAL_SAMPLERS[task](p), progress=bar.update)
            results.append(r)
            s = r.success
            row = {"arm": arm, "task": task, "seed": seed, **r.summary(),
                   "qp_failures": int(pol.controller.n_failures),
                   "qp_solves": int(pol.controller.n_solves),
                   "ik_rejected": int((~pol.goal_ok).sum())}
            if arm == "n3":
                row["failure_analysis"] = failure_analysis(p, r.records, task)
            out["cases"].append(row)
            lines.append(f"| {arm} | {task} | {seed} | {100 * s['rate']:.1f} % | [{100 * s['low']:.1f}, "
                         f"{100 * s['high']:.1f}] | {100 * r.collision['rate']:.1f} % | "
                         f"{r.mean_steps_to_settle:.0f} | {PAPER[(arm, task)]} |")
            if a.out:
                Path(a.out).write_text(json.dumps({**out, "table": lines}, default=float, indent=1))
        pl = pooled(results)
        lines.append(f"| {arm} | {task} | pooled | {100 * pl['success']['rate']:.1f} % | "
                     f"[{100 * pl['success']['low']:.1f}, {100 * pl['success']['high']:.1f}] | "
                     f"{100 * pl['collision']['rate']:.1f} % | | |")
    table = "\n".join(lines)
    print(table, file=sys.stderr)
    if a.table:
        Path(a.table).write_text(table + "\n")
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    run_main(main)
