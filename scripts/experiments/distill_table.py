"""The distillation table of a DAgger run beside the paper's (Table "Distillation at N = 2").

Evaluates every round's checkpoint of a ``scripts/train.py algo=dagger`` run directory (round 0
is behavior cloning) with the protocol at the evaluation seeds, on the run's task, and the
teacher on the same goals; prints a markdown table and one JSON object.

    python scripts/experiments/distill_table.py run_dir=outputs/dagger/RUN episodes=500
    python scripts/experiments/distill_table.py run_dir=RUN teacher=false summary=RUN/summary.json out=t.json
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import torch
import yaml
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, existing_file, key, parse, refuse_committed, seeds, train_run
from hybridrl.config import ConfigError, teacher_config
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


@dataclass
class Keys:
    run_dir: Optional[str] = key(check=train_run, allowed="a scripts/train.py algo=dagger run",
                                 default=None)
    episodes: int = key(ge=1, default=500)
    seeds: list[int] = seeds()
    # false: take the teacher row from the run's final evaluation (summary)
    teacher: bool = key(default=True)
    summary: Optional[str] = key(check=existing_file, null="none", default=None,
                                 allowed="the run's final JSON summary with its evaluation")
    table: Optional[str] = key(check=creatable, null="no file", default=None)
    out: Optional[str] = key(check=creatable, null="no file", default=None)  # the JSON result
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    if not (Path(a["run_dir"]) / "dagger_state.json").is_file():
        raise ConfigError(f"run_dir={a['run_dir']!r}: no dagger_state.json (an algo=dagger run)")
    refuse_committed(a, "out", a["out"])
    refuse_committed(a, "table", a["table"])


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("distill_table.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, no_teacher=not cfg["teacher"])
    torch.set_num_threads(1)
    run = Path(a.run_dir)
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    n = int(cfg["arm"]["n"]) if "n" in cfg.get("arm", {}) else 2
    task = cfg["task"]["name"]
    p = presets(n)
    env_kwargs = {k: cfg["env"][k] for k in ("obs_pressure", "obs_sincos", "pressure_model")
                  if k in cfg["env"]}
    tcfg = teacher_config(cfg["teacher"])  # the run's teacher (keys it lacks: today's YAML)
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
    out["command"] = "python scripts/experiments/distill_table.py " + " ".join(argv)
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    run_main(main)
