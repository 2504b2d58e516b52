"""The paper's future work, run: the estimator teacher distilled into a student that sees a
short history, and whether that carries mass and payload robustness.

    python scripts/experiments/history_student.py arm=n2 run_dir=runs/history_n2 scale=small \\
        teacher_from=docs/robustness_n2.json out=outputs/history_student_n2.json plot=true \\
        figure=outputs/figures/history_student_n2

For each student variant (``variants=[...]``, default ``h1:1:1`` and ``h5:5:4``: name, history H,
stride s; a fourth field ``states`` drops the past actions from the frames) one
``scripts/train.py algo=dagger`` run with

* the gated estimator teacher (``teacher.estimator=true``; its labels are fresh solves with
  the estimate it would hold at each visited state, ``goal_teacher.estimator_trace``),
* training rollouts cycled over perturbed plants (``train_plants``, default nominal,
  mass1.3, payload0.15 and payload0.30: *none* of the evaluation plants), the teacher's model
  nominal,
* ``env.history=H env.history_stride=s`` (H = 1: the same data and teacher without a history,
  the control),

then ``robustness.py`` on its export at the paper's conditions (mass x1.2 / x1.4, payload
0.10 / 0.25 kg) on the goals of ``teacher_from`` (an earlier robustness JSON whose teacher,
estimator-teacher and frozen-student rows are reused, so every row shares the goals).  Each step
is skipped when its output exists (an interrupted run continues).  Writes ``out`` (every
variant's pooled success per condition beside the reused rows), prints a markdown table and one
JSON line last; ``plot=true`` draws ``figure`` (default
``docs/figures/history_student_n<N>``).{png,pdf}; ``train=[key=value,...]`` goes to every
train.py call; ``dry_run=true`` prints the commands.  A committed file is replaced only with
``overwrite=true``.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

from hybridrl.cli import run_main
from hybridrl.cli.args import (arm, arm_n, creatable, existing_file, key, parse, plant_conditions,
                               refuse_committed)
from hybridrl.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
CONDITIONS = ["nominal", "mass1.2", "mass1.4", "payload0.10", "payload0.25"]

SCALES = {
    # per arm: widths, encoding; demo episodes, DAgger rounds, episodes per round, label stride,
    # epochs, rollout batch (a multiple of the plant count keeps the plants balanced)
    "small": {2: dict(widths="[512,512]", encode="none", demo_episodes=1000, rounds=1,
                      dagger_episodes=500, label_stride=2, epochs=25, rollout_batch=125),
              3: dict(widths="[1024,1024,1024]", encode="sincos", demo_episodes=600, rounds=1,
                      dagger_episodes=300, label_stride=2, epochs=20, rollout_batch=75)},
    "paper": {2: dict(widths="[512,512]", encode="none", demo_episodes=3400, rounds=2,
                      dagger_episodes=1000, label_stride=1, epochs=100, rollout_batch=250),
              3: dict(widths="[1024,1024,1024]", encode="sincos", demo_episodes=3400, rounds=3,
                      dagger_episodes=1000, label_stride=1, epochs=100, rollout_batch=250)},
}


def parse_variant(s: str) -> tuple:
    """``name:H:s`` or ``name:H:s:states`` (frames without the past actions) -> (name, H, s,
    with_actions)."""
    parts = s.split(":")
    try:
        name, h, st = parts[0], int(parts[1]), int(parts[2])
        if len(parts) > 4 or (len(parts) == 4 and parts[3] != "states"):
            raise ValueError
    except (ValueError, IndexError):
        raise ValueError(f"variant {s!r}; expected name:H:stride[:states], e.g. h5:5:4") from None
    if h < 1 or st < 1 or not name:
        raise ValueError(f"variant {s!r}: need a name, H >= 1 and stride >= 1")
    return name, h, st, len(parts) < 4


def train_cmd(run: Path, n: int, task: str, scale: dict, h: int, stride: int, actions: bool,
              plants: list, extra: list) -> list:
    return [PY, str(ROOT / "scripts" / "train.py"), "algo=dagger", f"arm=n{n}", f"task={task}",
            f"run_dir={run}", "teacher.estimator=true", f"env.history={h}",
            # the estimator teacher's labels carry the estimate of the visited trajectory:
            # the closed-loop demonstrations relabelled (the fresh demonstrator has none)
            "algo.demo_labels=relabel", "algo.demo_noise=0", "algo.demo_keep=settled",
            f"env.history_stride={stride}", f"env.history_actions={str(actions).lower()}",
            f"env.train_plants=[{','.join(plants)}]",
            f"student.widths={scale['widths']}", f"student.encode={scale['encode']}",
            f"budget.demo_episodes={scale['demo_episodes']}",
            f"budget.dagger_rounds={scale['rounds']}",
            f"budget.dagger_episodes={scale['dagger_episodes']}",
            f"budget.label_stride={scale['label_stride']}", f"budget.epochs={scale['epochs']}",
            f"budget.rollout_batch={scale['rollout_batch']}", "eval.final=false",
            "eval.teacher=false", *extra]


def robust_cmd(policy: Path, n: int, task: str, ref: dict, ref_path: str, out: Path) -> list:
    return [PY, str(ROOT / "scripts" / "experiments" / "robustness.py"), f"policy={policy}",
            f"arm=n{n}", f"task={task}", f"episodes={ref['episodes_per_seed']}",
            f"seeds=[{','.join(map(str, ref['seeds']))}]",
            f"conditions=[{','.join(ref['conditions'])}]", f"teacher_from={ref_path}",
            f"out={out}"]


def collect(ref: dict, variants: dict) -> dict:
    """Pooled success / collisions per policy and condition: the reference file's rows (frozen
    nominal student, teacher, estimator teacher) and each variant's student."""
    rows = {}
    for name, res in ref["results"].items():
        rows["frozen student (nominal teacher)" if name == "student" else name] = res
    for sup in ref.get("supplementary") or []:
        if (sup.get("teacher_estimator_cfg") or {}).get("gate_radius", 0.03) != 0.03:
            continue  # only the default gate's runs
        for name, res in sup["results"].items():
            if name == "teacher_estimator":
                for cond, v in res.items():
                    rows.setdefault(name, {}).setdefault(cond, v)
    for vname, res in variants.items():
        rows[vname] = res["results"]["student"]
    out = {}
    for name, res in rows.items():
        out[name] = {c: {"success": v["pooled"]["success"]["rate"],
                         "ci": [v["pooled"]["success"]["low"], v["pooled"]["success"]["high"]],
                         "collision": v["pooled"]["collision"]["rate"],
                         "episodes": v["pooled"]["episodes"]}
                     for c, v in res.items()}
    return out


def table(rows: dict, conditions: list) -> str:
    head = "| policy | " + " | ".join(conditions) + " |"
    lines = [head, "|---|" + "---|" * len(conditions)]
    for name, res in rows.items():
        cells = []
        for c in conditions:
            v = res.get(c)
            cells.append("-" if v is None else
                         f"{100 * v['success']:.1f} % [{100 * v['ci'][0]:.1f}, "
                         f"{100 * v['ci'][1]:.1f}], coll. {100 * v['collision']:.1f} %")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: dict, conditions: list, stem: str) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(rows)
    x = np.arange(len(conditions))
    w = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(9, 5))
    for i, name in enumerate(names):
        vals = [rows[name].get(c) for c in conditions]
        ys = [np.nan if v is None else 100 * v["success"] for v in vals]
        lo = [0 if v is None else 100 * (v["success"] - v["ci"][0]) for v in vals]
        hi = [0 if v is None else 100 * (v["ci"][1] - v["success"]) for v in vals]
        ax.bar(x + (i - (len(names) - 1) / 2) * w, ys, w, yerr=[lo, hi], capsize=2, label=name)
    ax.set_xticks(x, conditions)
    ax.set_ylabel("settled success (%)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    ax.set_title("Estimator teacher distilled with and without a history (95 % Wilson intervals)")
    fig.tight_layout()
    out = []
    for ext in ("png", "pdf"):
        path = f"{stem}.{ext}"
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=150)
        out.append(path)
    plt.close(fig)
    return out


def _variants(v) -> str | None:
    for x in v:
        try:
            parse_variant(str(x))
        except ValueError as err:
            return str(err)
    return None


@dataclass
class Keys:
    arm: str = arm("n2", ("n2", "n3"))
    task: Optional[str] = key(choices=("raw", "narrow", "widened"),
                              null="the reference's task, else raw at N=2, widened at 3",
                              default=None)
    run_dir: Optional[str] = key(check=creatable, default=None,
                                 allowed="the run directory (one train.py run per variant)")
    scale: str = key(choices=tuple(sorted(SCALES)), default="small")
    variants: list[str] = key(length=(1, None), check=_variants, default=["h1:1:1", "h5:5:4"],
                              allowed="a non-empty list of name:H:stride[:states]")
    train_plants: list[str] = key(length=(1, None), check=plant_conditions,
                                  default=["nominal", "mass1.3", "payload0.15", "payload0.30"])
    # a robustness.py result whose goals, teacher rows and frozen student are reused
    teacher_from: Optional[str] = key(check=existing_file, default=None,
                                      allowed="a robustness.py result JSON")
    out: Optional[str] = key(check=creatable, null="no file", default=None)  # the result JSON
    plot: bool = key(default=False)
    figure: Optional[str] = key(check=creatable, null="docs/figures/history_student_n<N>",
                                default=None)
    dry_run: bool = key(default=False)
    train: list[str] = key(default=[], allowed="a list of train.py overrides key=value")
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    if a["run_dir"] is None:
        raise ConfigError("run_dir: missing; allowed: the run directory (one train.py run per "
                          "variant)")
    if a["teacher_from"] is None:
        raise ConfigError("teacher_from: missing; allowed: a robustness.py result JSON")
    ref = json.loads(Path(a["teacher_from"]).read_text())
    if int(ref.get("n", 0)) != arm_n(a["arm"]):
        raise ConfigError(f"teacher_from={a['teacher_from']!r} is for N={ref.get('n')}, "
                          f"not arm={a['arm']}")
    refuse_committed(a, "out", a["out"])
    if a["plot"]:
        stem = figure_stem(a)
        refuse_committed({**a, "figure": stem}, "figure", stem + ".png", stem + ".pdf")


def figure_stem(a: dict) -> str:
    return a["figure"] or str(ROOT / "docs" / "figures" / f"history_student_{a['arm']}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("history_student.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    extra = [str(e) for e in a.train]
    variants = [parse_variant(v) for v in a.variants]
    plants = list(a.train_plants)
    ref = json.loads(Path(a.teacher_from).read_text())
    task = a.task or ref.get("task") or ("widened" if a.n == 3 else "raw")
    scale = SCALES[a.scale][a.n]
    out = Path(a.run_dir)
    results = {}
    for name, h, stride, actions in variants:
        run = out / name
        steps = [(run / "summary.json",
                  train_cmd(run, a.n, task, scale, h, stride, actions, plants, extra)),
                 (out / f"robustness_{name}.json",
                  robust_cmd(run / "export" / "student.pt2", a.n, task, ref, a.teacher_from,
                             out / f"robustness_{name}.json"))]
        for marker, cmd in steps:
            if a.dry_run:
                print(shlex.join(cmd))
            elif marker.exists():
                print(f"[history] {marker} exists; skipped", file=sys.stderr)
            else:
                print(f"[history] {shlex.join(cmd)}", file=sys.stderr, flush=True)
                out.mkdir(parents=True, exist_ok=True)
                subprocess.run(cmd, check=True)
        if not a.dry_run:
            what = "" if h == 1 else (", frames [x, a]" if actions else ", frames [x]")
            results[f"{name} (H={h}, s={stride}{what}), estimator teacher"] = json.loads(
                (out / f"robustness_{name}.json").read_text())
    if a.dry_run:
        return
    rows = collect(ref, results)
    conds = [c for c in CONDITIONS if any(c in r for r in rows.values())]
    res = {"n": a.n, "task": task, "scale": a.scale, "train_plants": plants,
           "variants": [list(v) for v in variants], "teacher_from": a.teacher_from,
           "episodes_per_seed": ref["episodes_per_seed"], "seeds": ref["seeds"],
           "command": shlex.join(["python", "scripts/experiments/history_student.py", *argv]),
           "rows": rows}
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=1))
    print(table(rows, conds))
    if a.plot:
        res["figures"] = plot(rows, conds, figure_stem(cfg))
    print(json.dumps({"json": a.out, "figures": res.get("figures"), "rows": len(rows)}))


if __name__ == "__main__":
    run_main(main)
