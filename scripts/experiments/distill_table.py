"""The distillation table of a DAgger run beside the paper's (Table "Distillation at N = 2").

Evaluates every round's checkpoint of a ``scripts/train.py algo=dagger`` run directory (round 0
is behavior cloning) with the protocol at the evaluation seeds, on the run's task, and the
teacher on the same goals; prints a markdown table and one JSON object.

    python scripts/experiments/distill_table.py --run-dir outputs/dagger/RUN --episodes 500
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import yaml
from tqdm import tqdm

from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.eval.protocol import PolicyAdapter, evaluate, pooled
from hybridrl.plant import presets
from hybridrl.policy import load_checkpoint
from hybridrl.teachers.goal_teacher import make_teacher_policy

PAPER_N2 = {"bc": ("55.4 %", "16.0 %", "136"), "dagger_1": ("90.3 % (3 seeds)", "0.6 %", "110"),
            "dagger_2": ("93.7 % (2 seeds)", "0.0 %", "106"),
            "teacher": ("95.0 % (student's goals)", "0.0 %", "")}


def _eval(policy, p, task, episodes, seed, env_kwargs, desc):
    with tqdm(total=episodes * 500, desc=desc, file=sys.stderr, mininterval=5) as bar:
        return evaluate(policy, p, episodes=episodes, seed=seed, goal_sampler=GOAL_SAMPLERS[task](p),
                        env_kwargs=env_kwargs, progress=bar.update)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 2000])
    ap.add_argument("--no-teacher", action="store_true",
                    help="take the teacher row from the run's final evaluation (--summary)")
    ap.add_argument("--summary", default=None,
                    help="the run's final JSON summary (train.py's last line) with its evaluation")
    ap.add_argument("--table", default=None)
    ap.add_argument("--json", default=None, help="also write the JSON result to this file")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    run = Path(a.run_dir)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    n = int(cfg["arm"]["n"]) if "n" in cfg.get("arm", {}) else 2
    task = cfg["task"]["name"]
    p = presets(n)
    env_kwargs = {k: cfg["env"][k] for k in ("obs_pressure", "obs_sincos", "pressure_model")
                  if k in cfg["env"]}
    tcfg = {k: v for k, v in cfg["teacher"].items() if k != "supported_n" and v is not None}
    state = json.loads((run / "dagger_state.json").read_text())
    rows = []
    for ck in sorted((run / "checkpoints").glob("round_*.pt"), key=lambda f: int(f.stem.split("_")[1])):
        k = int(ck.stem.split("_")[1])
        actor, _ = load_checkpoint(ck)

        def fn(obs, actor=actor):
            with torch.no_grad():
                return actor(obs.float())
        res = [_eval(PolicyAdapter(fn), p, task, a.episodes, s, env_kwargs, f"round {k} seed {s}")
               for s in a.seeds]
        rows.append(("bc" if k == 0 else f"dagger_{k}", res))
    if not a.no_teacher:
        res = [_eval(make_teacher_policy(p, tcfg, task), p, task,
                     a.episodes, s, {}, f"teacher seed {s}") for s in a.seeds]
        rows.append(("teacher", res))
    ev = state.get("evaluation", {})
    if a.summary:
        ev = json.loads(Path(a.summary).read_text()).get("evaluation", {})
    teacher_prev = [ev.get(f"teacher_seed{s}") for s in a.seeds]
    names = {"bc": "Behavior cloning only", "teacher": "MPC teacher, same goals"}
    lines = ["| Controller | Success per seed | Pooled (95 % CI) | Coll. | Steps | Paper (success, coll., steps) |",
             "|---|---|---|---|---|---|"]
    out = {"run_dir": str(run), "n": n, "task": task, "episodes": a.episodes, "seeds": a.seeds,
           "bc_heldout_action_rms": state.get("bc_heldout_action_rms"), "rows": {}}
    if a.no_teacher and all(t is not None for t in teacher_prev):
        # the run's own final evaluation of the teacher on the same seeds and goals
        class _R:  # the fields of EvalResult this table reads
            def __init__(self, d):
                self.success, self.collision = d["success"], d["collision"]
                self.divergence = d["divergence"]
                self.mean_steps_to_settle = d["mean_steps_to_settle"]
                self._d = d

            def summary(self):
                return self._d
        if all(t["episodes"] == a.episodes for t in teacher_prev):
            rows.append(("teacher", [_R(t) for t in teacher_prev]))
    for name, res in rows:
        pl = pooled(res)
        steps = [r.mean_steps_to_settle for r in res]
        label = names.get(name, f"DAgger round {name.split('_')[1]}" if name.startswith("dagger") else name)
        paper = PAPER_N2.get(name, ("", "", "")) if n == 2 else ("", "", "")
        per_seed = " / ".join("%.1f" % (100 * r.success["rate"]) for r in res)
        lines.append(f"| {label} | {per_seed} % | "
                     f"{100 * pl['success']['rate']:.1f} % [{100 * pl['success']['low']:.1f}, "
                     f"{100 * pl['success']['high']:.1f}] | {100 * pl['collision']['rate']:.1f} % | "
                     f"{sum(steps) / len(steps):.0f} | {', '.join(x for x in paper if x)} |")
        out["rows"][name] = {"per_seed": [r.summary() for r in res], "pooled": pl}
    table = "\n".join(lines)
    print(table, file=sys.stderr)
    if a.table:
        Path(a.table).write_text(table + "\n")
    out["command"] = "python scripts/experiments/distill_table.py " + " ".join(
        sys.argv[1:] if argv is None else argv)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()
