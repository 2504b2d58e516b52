"""The paper's future work, run: the estimator teacher distilled into a student that sees a
short history, and whether that carries mass and payload robustness.

    python scripts/experiments/history_student.py --n 2 --out runs/history_n2 --scale small \\
        --teacher-from docs/robustness_n2.json --json docs/history_student_n2.json --plot

For each student variant (``--variants``, default ``h1:1:1`` and ``h5:5:4``: name, history H,
stride s; a fourth field ``states`` drops the past actions from the frames) one
``scripts/train.py algo=dagger`` run with

* the gated estimator teacher (``teacher.estimator=true``; its labels are fresh solves with
  the estimate it would hold at each visited state, ``goal_teacher.estimator_trace``),
* training rollouts cycled over perturbed plants (``--train-plants``, default nominal,
  mass1.3, payload0.15 and payload0.30: *none* of the evaluation plants), the teacher's model
  nominal,
* ``env.history=H env.history_stride=s`` (H = 1: the same data and teacher without a history,
  the control),

then ``robustness.py`` on its export at the paper's conditions (mass x1.2 / x1.4, payload
0.10 / 0.25 kg) on the goals of ``--teacher-from`` (an earlier robustness JSON whose teacher,
estimator-teacher and frozen-student rows are reused, so every row shares the goals).  Each step
is skipped when its output exists (an interrupted run continues).  Writes ``--json`` (every
variant's pooled success per condition beside the reused rows), prints a markdown table and one
JSON line last; ``--plot`` draws ``docs/figures/history_student_n<N>.{png,pdf}``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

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
    return [PY, str(ROOT / "scripts" / "experiments" / "robustness.py"), "--policy", str(policy),
            "--n", str(n), "--task", task, "--episodes", str(ref["episodes_per_seed"]),
            "--seeds", *map(str, ref["seeds"]), "--conditions", ",".join(ref["conditions"]),
            "--teacher-from", ref_path, "--out", str(out)]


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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, choices=(2, 3), default=2)
    ap.add_argument("--task", default=None, help="goal task (default: raw at N=2, widened at 3)")
    ap.add_argument("--out", required=True, help="run directory (one train.py run per variant)")
    ap.add_argument("--scale", choices=sorted(SCALES), default="small")
    ap.add_argument("--variants", nargs="+", default=["h1:1:1", "h5:5:4"])
    ap.add_argument("--train-plants", default="nominal,mass1.3,payload0.15,payload0.30")
    ap.add_argument("--teacher-from", required=True, metavar="JSON",
                    help="robustness.py result whose goals, teacher rows and frozen student to reuse")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plot", action="store_true")
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("overrides", nargs="*", metavar="-- KEY=VALUE",
                    help="after --: overrides for every train.py call (e.g. labeller.backend=ray)")
    a = ap.parse_args(argv)
    extra = list(a.overrides)
    variants = [parse_variant(v) for v in a.variants]
    plants = [c.strip() for c in a.train_plants.split(",") if c.strip()]
    from hybridrl.teachers.perturb import parse_condition

    for c in plants:
        parse_condition(c)
    ref = json.loads(Path(a.teacher_from).read_text())
    if int(ref["n"]) != a.n:
        raise SystemExit(f"--teacher-from {a.teacher_from} is for N={ref['n']}, not --n {a.n}")
    task = a.task or ref.get("task") or ("widened" if a.n == 3 else "raw")
    scale = SCALES[a.scale][a.n]
    out = Path(a.out)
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
           "command": shlex.join(["python", *sys.argv]),
           "rows": rows}
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    print(table(rows, conds))
    if a.plot:
        res["figures"] = plot(rows, conds, str(ROOT / "docs" / "figures" /
                                                f"history_student_n{a.n}"))
    print(json.dumps({"json": a.json, "figures": res.get("figures"), "rows": len(rows)}))


if __name__ == "__main__":
    main()
