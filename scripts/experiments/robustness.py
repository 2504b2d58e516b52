"""Robustness of the frozen student and the nominal teacher (paper, "The student is no more
robust than its teacher", Fig. "robustness").

The *plant* is perturbed (``hybridrl.teachers.perturb.perturbed``): every mass and inertia
scaled by 1.2 and 1.4, or a point payload of 0.10 and 0.25 kg at the end-effector point.  The
student is an exported file (``hybridrl.policy.load_policy``), frozen; the teacher is the MPC
teacher built on the *nominal* ``presets(n)`` (its model, feedforward, canonicalization and
estimator stay nominal: only the plant changes).  By default the teacher carries the
model-based disturbance observer (``teachers.observer``, not in the paper: it estimates the
force its nominal model does not explain, and is never told the perturbation);
``teacher_cfg=[observer=false]`` gives the paper's MPC.  Goals are the nominal task's (the goal sampler
is built on the nominal model) and identical for every policy at a seed: the protocol's goal
draw depends only on the seed and the batch, and both are shared.

Per policy, condition and seed: settled success, collisions and divergence with Wilson 95 %
intervals, steps to settle and the final distance; pooled over the seeds; plus the final
distance of the misses (paper: every teacher miss ends 10 to 32 mm from the goal).

    python scripts/experiments/robustness.py policy=models/n2_dagger_student.pt2 arm=n2 \\
        episodes=200 seeds=[1000,2000] teacher_cfg=[ik_starts=yaw] \\
        estimator_conditions=[payload0.25,mass1.4] out=docs/robustness_n2.json plot=true

Conditions are ``nominal``, ``massX`` (plant masses and inertias times X) and ``payloadX``
(X kg at the end effector).  ``teacher_cfg=[key=value,...]`` overrides the teacher config read
from ``conf/teacher/<name>.yaml`` (keys: hybridrl/teachers/goal_teacher.py); the
estimator-gated teacher (``estimator=true`` on top of that config) runs at
``estimator_conditions`` (``[]`` to skip; ``estimator_cfg=[key=value]`` for it alone, e.g.
``[gate_radius=0.06]``).  ``append_to=JSON`` stores a run in that file's ``supplementary``
list (the figure and table then show it beside the main run).  ``plot=true`` writes
``plot_stem``.{png,pdf} (default under ``outputs/figures/``; ``plot_only=[JSON,...]`` redraws
from saved results; a committed file is replaced only with ``overwrite=true``;
``plot_robustness`` is callable by other scripts).  Prints one JSON object last.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import yaml
from tqdm import tqdm

from hybridrl.algos.runfiles import json_safe
from hybridrl.cli import run_main
from hybridrl.cli.args import (arm, arm_n, creatable, existing_file, existing_files, key, parse,
                               plant_conditions, refuse_committed, seeds)
from hybridrl.config import ConfigError, as_dict
from hybridrl.config import teacher_config as typed_teacher_config
from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.eval.metrics import rate
from hybridrl.eval.protocol import (COLLISION, DIVERGED, EVAL_SEEDS, SETTLED, TIMEOUT,
                                    PolicyAdapter, evaluate)
from hybridrl.plant import presets
from hybridrl.teachers import goal_teacher
from hybridrl.teachers.goal_teacher import make_teacher_policy
from hybridrl.teachers.perturb import parse_condition, plant_for

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_CONDITIONS = "nominal,mass1.2,mass1.4,payload0.10,payload0.25"
TASKS = ("raw", "narrow", "widened")
PROG = "robustness.py"

# The figures the paper's text states (success, %); the figure itself is not in the source.
# N = 2 nominal: "MPC teacher / student, identical goals 95.0 / 92.4 %" (Table "Two-segment arm").
# N = 3 nominal: the widened task's table (teacher 99.7 % on 300 goals, student 94.2 % pooled).
# Mass mismatch: "the student follows the teacher's curve" at N = 2 (no numbers are given).
PAPER = {
    2: {"teacher": {"nominal": 95.0, "payload0.25": 95.0},
        "student": {"nominal": 92.4, "payload0.25": 83.0}},
    3: {"teacher": {"nominal": 99.7, "payload0.10": 100.0, "payload0.25": 5.3},
        "student": {"nominal": 94.2, "payload0.10": 42.4}},
}
PAPER_TEXT = ("At 0.25 kg the teacher holds at N=2 (95.0 %) and collapses at N=3 (5.3 %), "
              "while the student reaches 83.0 % at N=2 and at N=3 drops to 42.4 % already at "
              "0.10 kg, where the teacher holds 100 %. Mass +20/+40 %: at N=2 the student "
              "follows the teacher's curve without collisions; at N=3 both degrade, the student "
              "more, two collisions at +40 %. Every teacher miss ends 10 to 32 mm from the goal.")


def parse_conditions(s: str) -> list:
    if s.strip().lower() in ("", "none"):
        return []
    out = [c.strip() for c in s.split(",") if c.strip()]
    for c in out:
        parse_condition(c)
    return out


def _value(v: str):
    return yaml.safe_load(v)


def teacher_config(overrides, name: str = "mpc") -> dict:
    """conf/teacher/<name>.yaml with ``key=value`` overrides applied and checked by the
    teacher's schema (``hybridrl.config.teacher_config``; less ``supported_n``, which no run
    here reads): a ``ConfigError`` names an unknown key or a bad value."""
    over = {}
    for kv in overrides or []:
        if "=" not in kv:
            raise ValueError(f"teacher_cfg entries must be key=value, got {kv!r}")
        k, v = kv.split("=", 1)
        over[k.strip()] = _value(v)
    cfg = as_dict(typed_teacher_config({"name": name, **over}))
    cfg.pop("supported_n")
    return cfg


def _overrides(v) -> str | None:
    bad = [kv for kv in v if "=" not in str(kv)]
    return f"{bad[0]!r} is not key=value" if bad else None


def _pool(results):
    """Pooled figures over seeds (EvalResults)."""
    o = np.concatenate([r.records["outcome"] for r in results])
    fd = 1e3 * np.concatenate([r.records["final_dist"] for r in results])
    steps = np.concatenate([r.records["settle_step"] for r in results])
    n = len(o)
    miss = fd[o != SETTLED]
    out = {"success": rate(int((o == SETTLED).sum()), n),
           "collision": rate(int((o == COLLISION).sum()), n),
           "divergence": rate(int((o == DIVERGED).sum()), n),
           "timeouts": int((o == TIMEOUT).sum()),
           "episodes": n,
           "mean_steps_to_settle": float(steps[o == SETTLED].mean()) if (o == SETTLED).any()
           else None,
           "final_distance_mm": {"median": float(np.median(fd)), "mean": float(fd.mean()),
                                 "p90": float(np.percentile(fd, 90))},
           "miss_final_distance_mm": ({"min": float(miss.min()), "median": float(np.median(miss)),
                                       "max": float(miss.max()),
                                       "within_10_32": int(((miss >= 10) & (miss <= 32)).sum()),
                                       "n": int(len(miss))} if len(miss) else None)}
    return out


def run(policy_path, n: int, episodes: int, seeds, task: str = "raw", teacher_overrides=(),
        conditions=None, estimator_conditions=None, batch=None, max_steps: int = 500,
        progress: bool = True, threads: int | None = None, partial_out=None,
        estimator_overrides=(), teacher_from: dict | None = None) -> dict:
    """The sweep; returns the result dict (see the module docstring).  partial_out: a JSON
    path rewritten after every condition (a cut-off run keeps what finished).
    estimator_overrides: ``key=value`` for the estimator-gated teacher only (on top of
    ``teacher_overrides`` and ``estimator=true``), e.g. ``gate_radius=0.06``.
    teacher_from: an earlier result dict whose teacher rows (and supplementary runs) are reused
    instead of re-run: only the student is evaluated.  It must match n, task, seeds, episodes,
    batch and max_steps, which fix the goals (the protocol's draw depends on nothing else)."""
    from hybridrl.policy import load_policy

    if task not in TASKS:
        raise ValueError(f"task={task!r}; allowed: {TASKS}")
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r} must be >= 1")
    conditions = parse_conditions(DEFAULT_CONDITIONS) if conditions is None else list(conditions)
    estimator_conditions = list(estimator_conditions or [])
    p = presets(n)
    lp = load_policy(policy_path, threads=threads)
    meta = dict(lp.metadata)
    if int(meta.get("N", n)) != n:
        raise ValueError(f"--n {n} but the export {policy_path} is for N={meta.get('N')}")
    student_kw = dict(meta.get("obs_options", {}))
    tcfg = teacher_config(teacher_overrides)
    tcfg_est = teacher_config([*teacher_overrides, "estimator=true", *estimator_overrides])
    policies = [("student", None, conditions), ("teacher", tcfg, conditions)]
    if estimator_conditions and not tcfg.get("estimator", False):
        policies.append(("teacher_estimator", tcfg_est, estimator_conditions))
    if teacher_from is not None:
        want = {"n": n, "task": task, "seeds": list(seeds), "episodes_per_seed": episodes,
                "max_steps": max_steps, "batch": batch}
        have = {k: teacher_from.get(k) for k in want}
        if have != want:
            raise ValueError(f"teacher_from does not match this run's goals: {have} vs {want}")
        policies = [("student", None, conditions)]
    sampler = GOAL_SAMPLERS[task](p)  # the nominal task's goals for every condition
    out = {"n": n, "task": task, "policy_file": str(policy_path),
           "student_meta": {k: meta.get(k) for k in ("N", "task", "algo", "config_hash",
                                                     "network")},
           "episodes_per_seed": episodes, "seeds": list(seeds), "max_steps": max_steps,
           "batch": batch,
           "conditions": conditions, "estimator_conditions": estimator_conditions,
           "teacher_cfg": tcfg, "teacher_estimator_cfg": tcfg_est,
           "teacher_ik_starts_supported": hasattr(goal_teacher, "IK_STARTS"),
           "results": {}, "paper": {k: v for k, v in PAPER.get(n, {}).items()},
           "paper_text": PAPER_TEXT}
    chunks = -(-episodes // min(int(batch or episodes), episodes))  # env batches per evaluation
    per_eval = chunks * max_steps  # progress ticks: one per batched env step
    total = sum(len(c) for _, _, c in policies) * len(seeds) * per_eval
    bar = tqdm(total=total, desc="robustness", unit="step", mininterval=5.0, file=sys.stderr,
               disable=not progress)
    goals = {}
    t0 = time.perf_counter()
    for name, cfg, conds in policies:
        out["results"][name] = {}
        for cond in conds:
            plant = plant_for(p, cond)
            per_seed, rs = {}, []
            t_c = time.perf_counter()
            for seed in seeds:
                if cfg is None:
                    pol, kw = PolicyAdapter(lp), student_kw
                else:
                    pol, kw = make_teacher_policy(p, cfg, task), {}
                bar.set_postfix_str(f"{name} {cond} seed {seed}")
                before = bar.n
                r = evaluate(pol, plant, episodes=episodes, seed=int(seed), goal_sampler=sampler,
                             max_steps=max_steps, batch=batch, env_kwargs=kw,
                             progress=bar.update)
                bar.update(per_eval - (bar.n - before))  # batches that ended early
                g = r.records["p_goal"]
                key = (cond, int(seed))
                if key in goals and not np.array_equal(goals[key], g):
                    raise RuntimeError(f"goals differ between policies at {cond} seed {seed}")
                goals.setdefault(key, g)
                s = r.summary()
                if cfg is not None:
                    s["ik_rejected"] = int((~pol.goal_ok).sum())
                    s["qp_failures"] = int(getattr(pol.controller, "n_failures", 0))
                per_seed[str(seed)] = s
                rs.append(r)
            out["results"][name][cond] = {"per_seed": per_seed, "pooled": _pool(rs),
                                          "wall_s": time.perf_counter() - t_c}
            if partial_out:
                Path(partial_out).write_text(json.dumps(json_safe({**out, "partial": True}),
                                                        indent=1))
    bar.close()
    if teacher_from is not None:
        for k in ("teacher_cfg", "teacher_estimator_cfg", "estimator_conditions"):
            out[k] = teacher_from.get(k)
        for name, res in teacher_from["results"].items():
            if name != "student":
                out["results"][name] = res
        if teacher_from.get("supplementary"):
            out["supplementary"] = [{**sup, "results": {k: v for k, v in sup["results"].items()
                                                        if k != "student"}}
                                    for sup in teacher_from["supplementary"]]
        out["teacher_rows_from"] = teacher_from.get("command")
    out["same_goals_across_policies"] = True  # checked above (raises otherwise)
    out["wall_s"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------------------------
# plot
# ----------------------------------------------------------------------------------------------
STYLE = {"student": ("C0", "o", "student (frozen)"),
         "teacher": ("C1", "s", "MPC teacher (nominal model, observer)"),
         "teacher_estimator": ("C2", "^", "MPC teacher + gated estimator")}


def _axis_of(cond: str):
    kind, level = parse_condition(cond)
    if kind == "nominal":
        return None, None
    return kind, level


def plot_robustness(results, stem="docs/figures/robustness", paper: bool = True) -> list:
    """Settled success vs plant perturbation: one panel for the mass scale and one for the
    payload (nominal at 1.0 / 0 kg in both), a line per policy (and per N when several result
    dicts are given) with Wilson 95 % bars, and the paper's stated points as open markers.
    results: one result dict of ``run`` or a list of them.  Writes ``stem``.png and .pdf."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if isinstance(results, dict):
        results = [results]
    # supplementary runs stored inside a result: a run of the main estimator config adds its
    # points to the main estimator line; another config (e.g. another gate) gets its own line
    merged, extra = [], []
    for res in results:
        res = {**res, "results": {k: dict(v) for k, v in res["results"].items()}}
        for sup in res.get("supplementary", []):
            est = sup["results"].get("teacher_estimator", {})
            if est and sup.get("teacher_estimator_cfg") == res.get("teacher_estimator_cfg"):
                res["results"].setdefault("teacher_estimator", {}).update(est)
            elif est:
                extra.append({"n": res["n"], "paper": {}, "results": {"teacher_estimator": est},
                              "_label": sup.get("label", ""), "_color": f"C{3 + len(extra)}"})
        merged.append(res)
    results = merged
    lines_all = results + extra
    # small horizontal offsets so that coinciding points and bars stay visible
    offsets = {}
    for ri, res in enumerate(lines_all):
        for name in res["results"]:
            offsets[(ri, name)] = len(offsets)
    n_lines = max(len(offsets), 1)
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), sharey=True)
    panels = {"mass_scale": (axes[0], "plant mass and inertia scale", 1.0),
              "payload": (axes[1], "end-effector payload (kg)", 0.0)}
    line_styles = ["-", "--", ":"]
    for ri, res in enumerate(lines_all):
        n = res["n"]
        ls = "--" if "_label" in res else line_styles[ri % len(line_styles)]
        for name, by_cond in res["results"].items():
            color, marker, label = STYLE.get(name, ("k", "x", name))
            if "_label" in res:
                color, label = res["_color"], f"{label}, {res['_label']}"
            elif name == "teacher_estimator" and "teacher_estimator_cfg" in res:
                label = f"{label}, gate {res['teacher_estimator_cfg'].get('gate_radius')} m"
            if len(results) > 1:
                label = f"N={n} {label}"
            for kind, (ax, _, x0) in panels.items():
                xs, ys, lo, hi = [], [], [], []
                for cond, v in by_cond.items():
                    k, level = _axis_of(cond)
                    if k is None:
                        x = x0
                    elif k == kind:
                        x = level
                    else:
                        continue
                    s = v["pooled"]["success"]
                    xs.append(x)
                    ys.append(100 * s["rate"])
                    lo.append(max(0.0, 100 * (s["rate"] - s["low"])))  # rounding at 0 / 1
                    hi.append(max(0.0, 100 * (s["high"] - s["rate"])))
                if not xs:
                    continue
                order = np.argsort(xs)
                step = 0.006 if kind == "mass_scale" else 0.004
                dx = (offsets[(ri, name)] - (n_lines - 1) / 2) * step
                xs, ys = np.asarray(xs)[order] + dx, np.asarray(ys)[order]
                err = np.vstack([np.asarray(lo)[order], np.asarray(hi)[order]])
                ax.errorbar(xs, ys, yerr=err, color=color, marker=marker, ls=ls, capsize=3,
                            label=label)
        if paper:
            for name, pts in res.get("paper", {}).items():
                color, marker, label = STYLE.get(name, ("k", "x", name))
                for kind, (ax, _, x0) in panels.items():
                    xs, ys = [], []
                    for cond, val in pts.items():
                        k, level = _axis_of(cond)
                        if k is None or k == kind:
                            xs.append(x0 if k is None else level)
                            ys.append(val)
                    if xs:
                        ax.plot(xs, ys, ls="none", marker=marker, mfc="none", mec=color, ms=9,
                                mew=1.5, label=f"paper N={n} {name}")
    for kind, (ax, xlabel, _) in panels.items():
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        ax.set_ylim(-2, 102)
    axes[0].set_ylabel("settled success (%)")
    handles = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    axes[0].legend(handles.values(), handles.keys(), fontsize=7, loc="lower left")
    ns = sorted({r["n"] for r in results})
    fig.suptitle(f"Robustness, N = {', '.join(map(str, ns))}: frozen student, nominal teacher "
                 f"(Wilson 95 % bars; open markers: paper)", fontsize=9)
    fig.tight_layout()
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        f = stem.with_suffix(f".{ext}")
        fig.savefig(f, dpi=150)
        rf = f.resolve()
        paths.append(str(rf.relative_to(ROOT)) if rf.is_relative_to(ROOT) else str(f))
    plt.close(fig)
    return paths


def table(res: dict) -> str:
    """Markdown table of pooled results beside the paper's stated points."""
    lines = ["| Condition | Policy | Success (pooled) | 95 % CI | Coll. | Median final dist. (mm) "
             "| Misses' final dist. (mm) | Paper |", "|---|---|---|---|---|---|---|---|"]
    conds = list(dict.fromkeys(c for v in res["results"].values() for c in v))
    for cond in conds:
        for name, by_cond in res["results"].items():
            if cond not in by_cond:
                continue
            v = by_cond[cond]["pooled"]
            s, c, m = v["success"], v["collision"], v["miss_final_distance_mm"]
            pap = res.get("paper", {}).get(name, {}).get(cond)
            miss = f"{m['min']:.1f}-{m['max']:.1f} (median {m['median']:.1f}, {m['n']})" if m \
                else "-"
            lines.append(f"| {cond} | {name} | {100 * s['rate']:.1f} % | [{100 * s['low']:.1f}, "
                         f"{100 * s['high']:.1f}] | {100 * c['rate']:.1f} % | "
                         f"{v['final_distance_mm']['median']:.2f} | {miss} | "
                         f"{'-' if pap is None else f'{pap:.1f} %'} |")
    for sup in res.get("supplementary", []):
        for name, by_cond in sup["results"].items():
            for cond, v in by_cond.items():
                s_, c_ = v["pooled"]["success"], v["pooled"]["collision"]
                m = v["pooled"]["miss_final_distance_mm"]
                miss = f"{m['min']:.1f}-{m['max']:.1f} (median {m['median']:.1f}, {m['n']})" \
                    if m else "-"
                lines.append(f"| {cond} | {name}, {sup.get('label', '')} | "
                             f"{100 * s_['rate']:.1f} % "
                             f"| [{100 * s_['low']:.1f}, {100 * s_['high']:.1f}] | "
                             f"{100 * c_['rate']:.1f} % | "
                             f"{v['pooled']['final_distance_mm']['median']:.2f} | {miss} | - |")
    return "\n".join(lines)


@dataclass
class Keys:
    policy: Optional[str] = key(check=existing_file, null="none: plot_only only",
                                allowed="the path of an exported student (.pt2 / .onnx / .json)",
                                default=None)
    arm: str = arm("n2")
    episodes: int = key(ge=1, default=200)
    seeds: list[int] = seeds(EVAL_SEEDS)
    task: str = key(choices=TASKS, default="raw")
    teacher_cfg: list[str] = key(check=_overrides, default=[])
    conditions: list[str] = key(check=plant_conditions, default=DEFAULT_CONDITIONS.split(","))
    estimator_conditions: list[str] = key(check=plant_conditions,
                                             default=["payload0.25", "mass1.4"])
    estimator_cfg: list[str] = key(check=_overrides, default=[])
    append_to: Optional[str] = key(check=existing_file, null="no", default=None)
    batch: Optional[int] = key(ge=1, null="every episode at once", default=None)
    max_steps: int = key(ge=1, default=500)
    out: Optional[str] = key(check=creatable, null="no file", default=None)
    plot: bool = key(default=False)
    plot_stem: str = key(check=creatable, default=str(ROOT / "outputs" / "figures" / "robustness"))
    plot_only: Optional[list[str]] = key(check=existing_files, length=(1, None),
                                         null="run the sweep", default=None)
    note: Optional[str] = key(default=None)
    teacher_from: Optional[str] = key(check=existing_file, null="run the teacher", default=None)
    overwrite: bool = key(default=False)


def _check(cfg: dict) -> None:
    if cfg["policy"] is None and not cfg["plot_only"]:
        raise ConfigError("policy=null: needs the path of an exported student (unless "
                          "plot_only=[JSON,...])")
    for name in ("teacher_cfg", "estimator_cfg"):
        try:
            teacher_config([*cfg["teacher_cfg"], *cfg[name]])
        except ValueError as err:
            raise ConfigError(f"{name}={cfg[name]!r}: {err}") from None
    if cfg["plot"] or cfg["plot_only"]:
        refuse_committed(cfg, "plot_stem", *(cfg["plot_stem"] + s for s in (".png", ".pdf")))
    if not cfg["plot_only"]:
        refuse_committed(cfg, "out", cfg["out"])
        refuse_committed(cfg, "append_to", cfg["append_to"])


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    a = parse(PROG, Keys, argv, __doc__, _check)
    if a is None:
        return None
    torch.set_num_threads(1)
    if a["plot_only"]:
        res = [json.loads(Path(f).read_text()) for f in a["plot_only"]]
        paths = plot_robustness(res, a["plot_stem"])
        print(json.dumps({"figures": paths}))
        return {"figures": paths}
    out = a["out"]
    res = run(a["policy"], arm_n(a["arm"]), a["episodes"], a["seeds"], a["task"],
              a["teacher_cfg"], a["conditions"], a["estimator_conditions"],
              batch=a["batch"], max_steps=a["max_steps"],
              partial_out=None if a["append_to"] else out, estimator_overrides=a["estimator_cfg"],
              teacher_from=json.loads(Path(a["teacher_from"]).read_text()) if a["teacher_from"]
              else None)
    res["command"] = "python scripts/experiments/robustness.py " + shlex.join(argv)
    if a["note"]:
        res["note"] = a["note"]
    if a["append_to"]:
        main_res = json.loads(Path(a["append_to"]).read_text())
        sup = json_safe({k: v for k, v in res.items() if k not in ("paper", "paper_text")})
        sup["label"] = a["note"] or " ".join(a["estimator_cfg"]) or "supplementary"
        main_res.setdefault("supplementary", []).append(sup)
        res = main_res
    res["table_md"] = table(res)
    res = json_safe(res)
    if a["append_to"]:
        out = a["append_to"]
    if a["plot"]:
        res["figures"] = plot_robustness(res, a["plot_stem"])
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(res, indent=1))
    print(res["table_md"], file=sys.stderr)
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    run_main(main)
