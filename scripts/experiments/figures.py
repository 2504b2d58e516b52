"""The report's figures (matplotlib, Agg backend), each written as PNG and PDF.

    python scripts/experiments/figures.py figure=latency            # docs/latency.json -> outputs/figures/latency
    python scripts/experiments/figures.py figure=hold json=H.json   # hold_test.py's JSON (last stdout line)
    python scripts/experiments/figures.py figure=hold run=true      # run hold_test.py at its default scale first
    python scripts/experiments/figures.py figure=distill summary=models/n2_dagger_student.run.json
    python scripts/experiments/figures.py figure=distill stages=stages.json teacher_k=434 teacher_n=500
    python scripts/experiments/figures.py figure=rq6 "runs=['N = 1, full plant=RUN/summary.json']"
    python scripts/experiments/figures.py figure=rollout3d policy=models/n3_widened_student.onnx seed=1000
    python scripts/experiments/figures.py figure=distill --help     # that figure's keys

The figure is the key ``figure`` (each figure has its own keys; ``--help`` lists them all).
A list of runs is one key, its items quoted where they hold a comma or ``: ``; a committed file
(``docs/figures/``) is replaced only with ``overwrite=true``.

* ``latency``: per-decision cost per method and N (log scale): bars at the median, whiskers up
  to the 95th percentile, the 5 ms control step and the MPC's 20 ms outer cadence as lines
  (``scripts/experiments/latency.py`` writes the JSON).
* ``hold``: the hold test (``scripts/experiments/hold_test.py``): per goal, the peak
  end-effector excursion under MPC (the 10 mm *held* threshold drawn) and the ring after a 1 mm
  bellows kick without the outer QP, per holding-pressure bin, beside the paper's ranges.
* ``distill``: the distillation progression: settled success per stage with Wilson 95 %
  intervals (``hybridrl.eval.metrics.wilson_interval``), the collision rate beside it, the
  teacher as a dotted line.  Input: a JSON list of stages ``{"label", "k", "n"}`` (or
  ``{"label", "rate", "low", "high"}``) with ``"collision"`` (a rate, or ``{"k", "n"}``), or a
  ``{"stages": [...], "teacher": {...}}`` object, or a ``train.py`` run summary (``rounds`` and
  ``evaluation`` keys, e.g. ``models/n2_dagger_student.run.json``).
* ``rq6``: SAC + HER learning curves (settled success vs frames from ``training.curve`` of
  ``algo.collect=stream`` run summaries, Wilson bands) with the paper's plateaus dashed.
* ``rollout3d``: one episode of an exported student (``hybridrl.policy.load_policy``; default
  the committed N = 3 student ``models/n3_widened_student.onnx``) in ``HybridArmEnv`` at a goal
  seed, the arm drawn in 3-D (rigid links and bellows from
  ``hybridrl.plant.kinematics.segment_frames``) at a few instants, with the end-effector path
  and the straight line from the start to the goal.

Each figure prints one JSON object last (the files written and what was plotted).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hybridrl.cli import run_main  # noqa: E402
from hybridrl.cli.args import (arm, arm_n, creatable, existing_file, key, parse,  # noqa: E402
                               refuse_committed)
from hybridrl.config import ConfigError, refuse_bad_input  # noqa: E402
from hybridrl.eval.metrics import wilson_interval  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
# a user's figures go under outputs/ by default; the committed ones in docs/figures/ are drawn
# by scripts/report.py, which names every out= (hybridrl.report.FIGURES)
FIG_DIR = ROOT / "outputs" / "figures"
PROG = "figures.py"
N_COLORS = {2: "#1f77b4", 3: "#d62728", 1: "#2ca02c", 4: "#9467bd", 5: "#8c564b"}

# paper, Table "Hold test": peak excursion and ring after a 1 mm kick (mm), per bin (kPa)
PAPER_HOLD = {30.0: {"peak": (0.0, 10.0), "ring": (1.2, 1.6), "held": "3/3"},
              50.0: {"peak": (8.0, 19.0), "ring": (3.8, 13.2), "held": "1/3"},
              70.0: {"peak": (13.0, 39.0), "ring": (7.6, 13.4), "held": "1/3"}}
# paper, Table "Distillation at N = 2" (settled success, collision rate)
PAPER_N2 = {"BC": (0.554, 0.16), "DAgger 1": (0.903, 0.006), "DAgger 2": (0.937, 0.0),
            "teacher": 0.950}


def save(fig, stem) -> list[str]:
    """Write ``stem``.png (150 dpi) and ``stem``.pdf; close the figure; return both paths."""
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for ext, kw in (("png", {"dpi": 150}), ("pdf", {})):
        path = stem.with_suffix(f".{ext}")
        fig.savefig(path, bbox_inches="tight", **kw)
        out.append(str(path))
    plt.close(fig)
    return out


# ---------------------------------------------------------------------------------------------
# latency
# ---------------------------------------------------------------------------------------------
def plot_latency(data: dict, stem, metric: str = "cpu") -> dict:
    """Log-scale bars of ``data["rows"]`` ({"n", "key", "label", "median_ms", "p95_ms"}, and
    ``cpu_median_ms``/``cpu_p95_ms`` where measured): one group per method, one bar per N
    (median), whiskers to p95; lines at ``control_step_ms`` and ``mpc_cadence_ms``.
    metric: ``"cpu"`` (thread CPU time, robust to preemption on a loaded machine; rows without
    it fall back to wall time and say so in their tick label) or ``"wall"``.
    Returns {"files", "methods", "ns", "plotted": {key: {n: (median, p95, metric)}}}."""
    if metric not in ("cpu", "wall"):
        raise ValueError(f"metric={metric!r}; allowed: 'cpu', 'wall'")
    rows = data["rows"]
    if not rows:
        raise ValueError("latency data has no rows")
    methods, labels = [], {}
    for r in rows:
        if r["key"] not in labels:
            methods.append(r["key"])
            labels[r["key"]] = r["label"]

    def pick(r):
        if metric == "cpu" and "cpu_median_ms" in r:
            return r["cpu_median_ms"], r["cpu_p95_ms"], "cpu"
        return r["median_ms"], r["p95_ms"], "wall"

    plotted = {}
    for r in rows:
        plotted.setdefault(r["key"], {})[int(r["n"])] = pick(r)
    for m in methods:
        if metric == "cpu" and any(v[2] == "wall" for v in plotted[m].values()):
            labels[m] += " (wall)"
    ns = sorted({int(r["n"]) for r in rows})
    by = {(r["key"], int(r["n"])): r for r in rows}
    width = 0.8 / len(ns)
    fig, ax = plt.subplots(figsize=(1.0 + 1.05 * len(methods), 4.2))
    x0 = np.arange(len(methods))
    for j, n in enumerate(ns):
        xs, med, err = [], [], []
        for i, m in enumerate(methods):
            r = by.get((m, n))
            if r is None:
                continue
            xs.append(x0[i] + (j - (len(ns) - 1) / 2) * width)
            m50, m95, _ = pick(r)
            med.append(m50)
            err.append(max(m95 - m50, 0.0))
        ax.bar(xs, med, width * 0.92, color=N_COLORS.get(n, f"C{j}"), label=f"N = {n} (median)",
               yerr=[np.zeros(len(err)), err], capsize=2.5, error_kw={"elinewidth": 0.8})
    step = data.get("control_step_ms", 5.0)
    ax.axhline(step, color="k", ls="--", lw=1.0, label=f"{step:g} ms control step")
    cad = data.get("mpc_cadence_ms")
    if cad:
        ax.axhline(cad, color="0.45", ls=":", lw=1.2, label=f"{cad:g} ms MPC outer cadence")
    ax.set_yscale("log")
    top = max([cad or 0.0, step] + [v[1] for d in plotted.values() for v in d.values()])
    ax.set_ylim(top=4 * top)
    ax.set_xticks(x0)
    ax.set_xticklabels([labels[m].replace("ONNX Runtime", "ONNX RT").replace(", ", ",\n")
                        for m in methods], fontsize=8)
    ax.set_ylabel("per-decision cost (ms, one thread)")
    load = data.get("load_avg_start")
    ttl = (f"Per-decision cost ({'thread CPU' if metric == 'cpu' else 'wall-clock'} time): "
           "bar = median, whisker = 95th percentile")
    if load:
        ttl += f" (load average {load[0]:.1f} on {data.get('machine', {}).get('cpus', '?')} cores)"
    ax.set_title(ttl, fontsize=9)
    ax.grid(axis="y", which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="upper center", ncol=2, framealpha=0.95)
    return {"files": save(fig, stem), "methods": methods, "ns": ns, "metric": metric,
            "plotted": plotted}


# ---------------------------------------------------------------------------------------------
# hold test
# ---------------------------------------------------------------------------------------------
def plot_hold(data: dict, stem, tol_mm: float = 10.0, resolution_mm: float = 0.01) -> dict:
    """Two panels from a hold_test.py result ({"n", "rows": [{"bin_kpa", "held", "goals",
    "peak_excursion_mm": [k], "ring_after_1mm_kick_mm": [k]}]}): per-goal points per bin beside
    the paper's range (grey bar), log scale.  hold_test.py rounds to ``resolution_mm``: a value
    below it (a 0 in the JSON) is drawn at half of it as a down-pointing triangle.
    Returns {"files", "bins", "below_resolution": {panel: count}}."""
    rows = sorted(data["rows"], key=lambda r: r["bin_kpa"])
    if not rows:
        raise ValueError("hold-test data has no rows")
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.8))
    panels = (("peak_excursion_mm", "peak", "(a) MPC from the static equilibrium: peak excursion"),
              ("ring_after_1mm_kick_mm", "ring", "(b) no outer QP: ring after a 1 mm kick"))
    bins = [float(r["bin_kpa"]) for r in rows]
    floor = resolution_mm / 2
    below = {}
    for ax, (column, pk, title) in zip(axes, panels):
        seen = set()

        def lab(name):  # each legend entry once per panel
            if name in seen:
                return None
            seen.add(name)
            return name

        vals = [np.asarray(r.get(column, []), dtype=float) for r in rows]
        below[pk] = int(sum((v < resolution_mm).sum() for v in vals))
        for i, (r, v) in enumerate(zip(rows, vals)):
            if v.size:
                jitter = np.linspace(-0.08, 0.08, v.size) if v.size > 1 else np.zeros(1)
                held = v < tol_mm if pk == "peak" else np.ones(v.size, bool)
                tiny = v < resolution_mm
                ok = held & ~tiny
                if ok.any():
                    ax.scatter(i + jitter[ok], v[ok], color="C0", zorder=3, s=22,
                               label=lab("ours, held" if pk == "peak" else "ours (per goal)"))
                if tiny.any():
                    ax.scatter(i + jitter[tiny], np.full(int(tiny.sum()), floor), color="C0",
                               marker="v", zorder=3, s=26,
                               label=lab(f"ours, < {resolution_mm:g} mm"))
                if (~held).any():
                    ax.scatter(i + jitter[~held], v[~held], color="C3", marker="x", zorder=3,
                               s=28, label=lab("ours, lost"))
            ref = PAPER_HOLD.get(float(r["bin_kpa"]))
            if ref:
                lo, hi = ref[pk]
                lo = max(lo, floor / 2)
                ax.bar(i + 0.3, hi - lo, 0.14, bottom=lo, color="0.75", zorder=1,
                       label=lab("paper (range)"))
            if pk == "peak":
                ax.annotate(f"held {r['held']}/{r['goals']}", (i, 1.0),
                            xycoords=("data", "axes fraction"), xytext=(0, -12),
                            textcoords="offset points", ha="center", fontsize=8)
        if pk == "peak":
            ax.axhline(tol_mm, color="k", ls="--", lw=0.9, label=f"{tol_mm:g} mm (held)")
        ax.set_yscale("log")
        pos = [x for v in vals for x in v[v >= resolution_mm]]
        pos += [PAPER_HOLD[b][pk][0] for b in bins if b in PAPER_HOLD and PAPER_HOLD[b][pk][0] > 0]
        ax.set_ylim(bottom=floor / 2 if below[pk] or not pos else min(pos) / 2)
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels([f"{b:g} kPa" for b in bins])
        ax.set_xlabel("holding pressure bin")
        ax.set_ylabel("end-effector excursion (mm)")
        ax.set_title(title, fontsize=9)
        ax.grid(axis="y", which="both", alpha=0.25)
        ax.legend(fontsize=7, loc="center left" if pk == "peak" else "lower right")
    fig.suptitle(f"Hold test, N = {data.get('n', '?')}, {data.get('steps', '?')} steps, "
                 f"P_max = {data.get('p_max_kpa', '?')} kPa", fontsize=10)
    return {"files": save(fig, stem), "bins": bins, "below_resolution": below}


# ---------------------------------------------------------------------------------------------
# distillation progression
# ---------------------------------------------------------------------------------------------
def _rate(v) -> dict:
    """{"k", "n"} | {"rate"[, "low", "high"]} | a float -> {"rate", "low", "high"[, "k", "n"]}
    (Wilson 95 % interval where counts are given)."""
    if v is None:
        return None
    if isinstance(v, (int, float)):
        return {"rate": float(v), "low": None, "high": None}
    if "k" in v and "n" in v:
        k, n = int(v["k"]), int(v["n"])
        lo, hi = wilson_interval(k, n)
        return {"rate": k / n, "low": lo, "high": hi, "k": k, "n": n}
    return {"rate": float(v["rate"]), "low": v.get("low"), "high": v.get("high")}


def _counts(rate: float, n: int) -> dict:
    k = int(round(rate * n))
    if abs(k / n - rate) > 1e-6:
        raise ValueError(f"rate {rate} is not a count over n = {n} (k / n for an integer k)")
    return {"k": k, "n": n}


def stages_from_summary(summary: dict, round_episodes: int, seeds=None) -> tuple[list, dict]:
    """Stages and teacher of a ``train.py`` run summary: every round's held-out success (round
    0 is behavior cloning; counts over ``round_episodes``), then the selected round at the
    evaluation seeds, pooled; the teacher pooled over the same seeds."""
    stages = []
    for r in summary.get("rounds", []):
        k = int(r["round"])
        stages.append({"label": "BC" if k == 0 else f"DAgger {k}",
                       **_counts(float(r["success"]), round_episodes),
                       "collision": _counts(float(r["collision"]), round_episodes),
                       "goals": f"held-out, {round_episodes} episodes"})
    final, teacher = final_stage(summary, seeds)
    return stages + ([final] if final else []), teacher


def final_stage(summary: dict, seeds=None) -> tuple[dict | None, dict | None]:
    """The selected round at the evaluation seeds of a ``train.py`` summary, pooled, and the
    teacher on the same goals (None where the run has no such evaluation)."""
    stage = None
    ev = summary.get("evaluation") or {}
    seeds = seeds or sorted({int(key.rsplit("seed", 1)[1]) for key in ev if "seed" in key})
    teacher = None
    if seeds and all(f"student_seed{s}" in ev for s in seeds):
        k = sum(ev[f"student_seed{s}"]["success"]["k"] for s in seeds)
        n = sum(ev[f"student_seed{s}"]["success"]["n"] for s in seeds)
        kc = sum(ev[f"student_seed{s}"]["collision"]["k"] for s in seeds)
        best = summary.get("best_round")
        name = "BC" if best == 0 else f"DAgger {best}"
        stage = {"label": f"{name}, final eval", "k": k, "n": n, "collision": {"k": kc, "n": n},
                 "goals": "seeds " + ", ".join(map(str, seeds)) + f", {n} episodes pooled"}
    if seeds and all(f"teacher_seed{s}" in ev for s in seeds):
        teacher = {"k": sum(ev[f"teacher_seed{s}"]["success"]["k"] for s in seeds),
                   "n": sum(ev[f"teacher_seed{s}"]["success"]["n"] for s in seeds),
                   "label": "MPC teacher, seeds " + ", ".join(map(str, seeds))}
    return stage, teacher


def plot_distill(stages: list, teacher: dict | None, stem, title: str | None = None,
                 paper: dict | None = None) -> dict:
    """Bars of settled success per stage with Wilson 95 % intervals, the collision rate beside
    each (with its interval where counts are given), the teacher as a dotted line.  ``paper``:
    optional {label: (success, collision), "teacher": rate} drawn as markers / a grey line.
    Returns {"files", "success": [{"label", "rate", "low", "high"}], "collision": [...]}."""
    if not stages:
        raise ValueError("no stages to plot")
    succ = [_rate({k: s[k] for k in ("k", "n", "rate", "low", "high") if k in s})
            for s in stages]
    coll = [_rate(s.get("collision")) for s in stages]
    x = np.arange(len(stages))
    fig, ax = plt.subplots(figsize=(1.6 + 1.25 * len(stages), 4.0))
    w = 0.38

    def bars(xs, rs, color, label, hatch=None):
        val = np.array([100 * r["rate"] for r in rs])
        # (a Wilson bound can miss the rate by rounding, e.g. low = 4e-19 at k = 0)
        lo = np.array([max(100 * (r["rate"] - r["low"]), 0.0) if r["low"] is not None else 0.0
                       for r in rs])
        hi = np.array([max(100 * (r["high"] - r["rate"]), 0.0) if r["high"] is not None else 0.0
                       for r in rs])
        ax.bar(xs, val, w, color=color, hatch=hatch, edgecolor="k", lw=0.5, label=label,
               yerr=[lo, hi], capsize=3, error_kw={"elinewidth": 0.9})
        for xi, v, h in zip(xs, val, hi):
            ax.text(xi, v + h + 1.0, f"{v:.1f}", ha="center", va="bottom", fontsize=7)

    bars(x - w / 2, succ, "C0", "settled success (95 % Wilson CI)")
    cx = [xi + w / 2 for xi, c in zip(x, coll) if c is not None]
    if cx:
        bars(np.array(cx), [c for c in coll if c is not None], "C3", "collision rate", hatch="//")
    t = _rate(teacher) if teacher else None
    if t is not None:
        ax.axhline(100 * t["rate"], color="k", ls=":", lw=1.4,
                   label=f"{teacher.get('label', 'teacher')}: {100 * t['rate']:.1f} %")
        if t["low"] is not None:
            ax.axhspan(100 * t["low"], 100 * t["high"], color="k", alpha=0.06, lw=0)
    if paper:
        px = [(xi - w / 2, 100 * paper[s["label"]][0]) for xi, s in zip(x, stages)
              if s["label"] in paper]
        if px:
            ax.scatter(*zip(*px), marker="D", color="0.3", zorder=4, s=20, label="paper, success")
        px = [(xi + w / 2, 100 * paper[s["label"]][1]) for xi, s in zip(x, stages)
              if s["label"] in paper and len(paper[s["label"]]) > 1]
        if px:
            ax.scatter(*zip(*px), marker="v", color="0.3", zorder=4, s=22,
                       label="paper, collisions")
        if "teacher" in paper:
            ax.axhline(100 * paper["teacher"], color="0.5", ls="-.", lw=0.9,
                       label=f"paper teacher: {100 * paper['teacher']:.1f} %")
    ax.set_xticks(x)
    ax.set_xticklabels([s["label"].replace(", ", ",\n") for s in stages], fontsize=8)
    ax.set_ylim(0, 105)
    ax.set_ylabel("rate (%)")
    ax.set_title(title or "Distillation progression", fontsize=9)
    ax.grid(axis="y", alpha=0.25)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3,
              frameon=False)
    keep = ("rate", "low", "high")
    return {"files": save(fig, stem),
            "success": [{"label": s["label"], **{k: r[k] for k in keep}} for s, r in zip(stages, succ)],
            "collision": [None if c is None else {"label": s["label"], **{k: c[k] for k in keep}}
                          for s, c in zip(stages, coll)],
            "teacher": None if t is None else {k: t[k] for k in keep}}


# ---------------------------------------------------------------------------------------------
# 3-D rollout
# ---------------------------------------------------------------------------------------------
def rollout(policy, p, seed: int, task: str = "raw", env_kwargs: dict | None = None,
            max_steps: int = 500) -> dict:
    """One episode of ``policy`` (obs [1, D] -> action [1, 2N]) in ``HybridArmEnv`` with goal
    seed ``seed``: {"q": [T+1, 2N], "p_ee": [T+1, 3], "p_goal": [3], "outcome", "steps",
    "final_dist_mm"} (numpy, float64)."""
    import torch

    from hybridrl.envs.goal_env import HybridArmEnv
    from hybridrl.envs.goals import GOAL_SAMPLERS
    from hybridrl.rollout import episodes

    if task not in GOAL_SAMPLERS:
        raise ValueError(f"task={task!r}; allowed: {sorted(GOAL_SAMPLERS)}")
    env = HybridArmEnv(p, batch_size=1, max_steps=max_steps, seed=int(seed),
                       goal_sampler=GOAL_SAMPLERS[task](p), **(env_kwargs or {}))

    def q_of(x):  # state [1, 6N] -> q [2N] = [theta_i, L_i]
        return env.state_layout.take(x, "q")[0].double().numpy()

    qs, ee, outcome = [], [], "timeout"

    def start(td):
        qs.append(q_of(td["state"]))
        ee.append(td["achieved_goal"][0].double().numpy())

    for st in episodes(env, lambda td: torch.as_tensor(policy(td["observation"])), max_steps,
                       reset=start):
        nxt = st.next
        qs.append(q_of(nxt["state"]))
        ee.append(nxt["achieved_goal"][0].double().numpy())
        if bool(nxt["done"].any()):
            outcome = next((f for f in ("settled", "collision", "diverged")
                            if bool(nxt[f].any())), outcome)
    p_goal = nxt["desired_goal"][0].double().numpy()
    return {"q": np.stack(qs), "p_ee": np.stack(ee), "p_goal": p_goal, "outcome": outcome,
            "steps": len(qs) - 1, "final_dist_mm": float(1e3 * np.linalg.norm(ee[-1] - p_goal))}


def arm_polyline(p, q) -> tuple[list, list]:
    """Rigid links and bellows of configuration q [2N] as lists of (start [3], end [3]) points
    (world, m): link i from the revolute joint to the bellows' bottom plate, bellows i to its top
    plate; the end-effector offset is appended to the links."""
    import torch

    from hybridrl.plant.kinematics import mv3, segment_frames

    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    R, o_rev, o_plate = segment_frames(p, qt)
    links, bellows = [], []
    for i in range(p.n):
        bottom = o_rev[i] + R[i, :, 2] * p.link_lengths[i]
        links.append((o_rev[i].numpy(), bottom.numpy()))
        bellows.append((bottom.numpy(), o_plate[i].numpy()))
    ee = o_plate[-1] + mv3(R[-1], torch.tensor(p.ee_offset, dtype=qt.dtype))
    links.append((o_plate[-1].numpy(), ee.numpy()))
    return links, bellows


def plot_rollout3d(traj: dict, p, stem, snapshots: int = 4, title: str | None = None) -> dict:
    """The arm at ``snapshots`` instants of ``traj`` (from ``rollout``; the last one solid),
    the end-effector path, the start and goal, and the straight line start -> goal."""
    q, ee, goal = np.asarray(traj["q"]), np.asarray(traj["p_ee"]), np.asarray(traj["p_goal"])
    fig = plt.figure(figsize=(6.2, 5.6))
    ax = fig.add_subplot(projection="3d")
    T = len(q) - 1
    idx = sorted({int(round(v)) for v in np.linspace(0, T, max(snapshots, 2))})
    for j, t in enumerate(idx):
        alpha = 0.25 + 0.75 * (j / max(len(idx) - 1, 1))
        last = t == idx[-1]
        links, bellows = arm_polyline(p, q[t])
        for a, b in links:
            ax.plot(*zip(a * 1e3, b * 1e3), color="0.2", lw=3.0 if last else 1.5, alpha=alpha,
                    label="rigid links" if last and (a is links[0][0]) else None)
        for a, b in bellows:
            ax.plot(*zip(a * 1e3, b * 1e3), color="C1", lw=6.0 if last else 3.0, alpha=alpha,
                    solid_capstyle="butt", label="bellows" if last and (a is bellows[0][0]) else None)
    mm = ee * 1e3
    ax.plot(mm[:, 0], mm[:, 1], mm[:, 2], color="C0", lw=1.4, label="end-effector path")
    g = goal * 1e3
    ax.plot(*zip(mm[0], g), color="C2", ls="--", lw=1.0, label="straight line to the goal")
    ax.scatter(*mm[0], color="C0", marker="o", s=25, label="start")
    ax.scatter(*g, color="C2", marker="*", s=120, label="goal", depthshade=False)
    ax.scatter(0, 0, 0, color="k", marker="s", s=20)
    pts = np.concatenate([mm, g[None], np.zeros((1, 3))])
    for a, b in arm_polyline(p, q[-1])[0] + arm_polyline(p, q[-1])[1]:
        pts = np.concatenate([pts, a[None] * 1e3, b[None] * 1e3])
    c, r = (pts.max(0) + pts.min(0)) / 2, (pts.max(0) - pts.min(0)).max() / 2 * 1.05
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(c[2] - r, -r * 0.2), max(c[2] - r, -r * 0.2) + 2 * r)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title or (f"N = {p.n}: {traj['outcome']} after {traj['steps']} steps, final "
                           f"distance {traj['final_dist_mm']:.1f} mm"), fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    return {"files": save(fig, stem), "snapshots": idx}


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------
def _cmd_latency(a):
    data = json.loads(Path(a.json).read_text())
    return plot_latency(data, a.out, a.metric)


def _cmd_hold(a):
    if a.json and Path(a.json).exists():
        data, source = json.loads(Path(a.json).read_text().strip().splitlines()[-1]), a.json
    elif a.run or not a.json:
        import contextlib
        import io

        from hybridrl.scripts import load_script

        hold_test = load_script("experiments/hold_test.py")

        with contextlib.redirect_stdout(io.StringIO()):
            data = hold_test.main([f"arm={a.arm}"])
        save_to = Path(a.json or ROOT / "outputs" / f"hold_test_{a.arm}.json")
        save_to.parent.mkdir(parents=True, exist_ok=True)
        save_to.write_text(json.dumps(data) + "\n")
        source = f"ran hold_test.py arm={a.arm} (its defaults otherwise), saved to {save_to}"
    else:
        raise ConfigError(f"json={a.json!r}: no such file (run=true runs the hold test)")
    return {**plot_hold(data, a.out), "source": source, "data": data}


def _cmd_distill(a):
    paper = None
    if a.summary:
        summary = json.loads(Path(a.summary).read_text())
        n_round = a.round_episodes
        cfg_path = Path(str(a.summary).removesuffix(".run.json") + ".config.yaml")
        if Path(a.summary).name == "summary.json":  # a run directory: train.py's config.yaml
            cfg_path = Path(a.summary).with_name("config.yaml")
        if n_round is None and cfg_path.exists():
            import yaml

            n_round = int(yaml.safe_load(cfg_path.read_text())["budget"]["round_eval_episodes"])
        if n_round is None:
            raise ConfigError("round_episodes=null: needed, there is no <stem>.config.yaml (or "
                              "a run directory's config.yaml) beside the summary")
        stages, teacher = stages_from_summary(summary, n_round)
        n = summary.get("arm")
        title = a.title or (f"Distillation at N = {n} ({summary.get('task')} task)\nrounds: "
                            f"{n_round} held-out episodes each; final eval and teacher: the "
                            f"evaluation seeds, pooled")
        if a.paper_n2:
            paper = dict(PAPER_N2)
    else:
        raw = json.loads(Path(a.stages).read_text())
        if isinstance(raw, dict) and "rows" in raw:  # a distill_table.py out= result
            stages, teacher = stages_from_distill_table(raw)
        else:
            stages, teacher = (raw, None) if isinstance(raw, list) else (raw["stages"],
                                                                          raw.get("teacher"))
        title = a.title
        if a.paper_n2:
            paper = dict(PAPER_N2)
    for item in a.append_summary:
        label, _, path = item.rpartition("=")
        final, t_extra = final_stage(json.loads(Path(path).read_text()))
        if final is None:
            raise ConfigError(f"append_summary: {path}: the run has no final evaluation")
        stages.append({**final, "label": label})
        teacher = teacher or t_extra
    if a.teacher_summary:
        _, teacher = final_stage(json.loads(Path(a.teacher_summary).read_text()))
        if teacher is None:
            raise ConfigError(f"teacher_summary={a.teacher_summary!r}: no teacher evaluation")
    if a.teacher_k is not None:
        teacher = {"k": a.teacher_k, "n": a.teacher_n, "label": "MPC teacher"}
    elif a.teacher_rate is not None:
        teacher = {"rate": a.teacher_rate, "label": "MPC teacher"}
    return {**plot_distill(stages, teacher, a.out, title, paper), "stages": stages}


def stages_from_distill_table(res: dict):
    """Stages (pooled counts per round) and teacher of a ``distill_table.py out=...`` result."""
    names = {"bc": "BC"}
    stages, teacher = [], None
    for name, row in res["rows"].items():
        pl = row["pooled"]
        item = {"label": names.get(name, name.replace("dagger_", "DAgger ")),
                "k": pl["success"]["k"], "n": pl["success"]["n"],
                "collision": {"k": pl["collision"]["k"], "n": pl["collision"]["n"]}}
        if name == "teacher":
            teacher = {**item, "label": "MPC teacher, same goals"}
        else:
            stages.append(item)
    return stages, teacher


def _cmd_rollout3d(a):
    import torch

    from hybridrl.plant import presets
    from hybridrl.policy import load_policy

    torch.set_num_threads(1)
    pol = load_policy(a.policy, threads=1)
    meta = pol.metadata
    want = arm_n(a.arm)
    n = int(meta.get("N", want or 0) or want)
    if want is not None and want != n:
        raise ConfigError(f"arm={a.arm} but the export {a.policy} is for N = {n}")
    p = presets(n)
    task = a.task or meta.get("task", "raw")
    env_kwargs = dict(meta.get("obs_options", {}))
    tried = []
    for s in range(a.seed, a.seed + max(a.tries, 1)):
        traj = rollout(pol, p, s, task, env_kwargs)
        tried.append({"seed": s, "outcome": traj["outcome"], "steps": traj["steps"]})
        if traj["outcome"] == "settled" or a.tries <= 1:
            break
    title = (f"N = {n} student ({Path(a.policy).name}, {task} task), goal seed {tried[-1]['seed']}: "
             f"{traj['outcome']} after {traj['steps']} steps, final distance "
             f"{traj['final_dist_mm']:.1f} mm")
    out = a.out or str(FIG_DIR / f"rollout3d_n{n}")
    refuse_committed({**vars(a), "out": out}, "out", out + ".png", out + ".pdf")
    res = plot_rollout3d(traj, p, out, a.snapshots, title)
    return {**res, "n": n, "task": task, "tried": tried, "outcome": traj["outcome"],
            "steps": traj["steps"], "final_dist_mm": traj["final_dist_mm"],
            "p_goal_m": traj["p_goal"].tolist()}


# ---------------------------------------------------------------------------------------------
# held-out success against labels
# ---------------------------------------------------------------------------------------------
def label_curve(rounds: list) -> list[tuple[int, float]]:
    """(cumulative labels, held-out success) per round of a DAgger run's ``rounds`` records:
    every sample of the aggregate is one fresh teacher solve (relabelled or fresh-solve
    demonstrations, labelled student states), so the aggregate size is the labels spent."""
    return [(int(r["aggregate"]), float(r["success"])) for r in rounds if "success" in r]


def plot_labels(curves: dict, stem, title: str | None = None) -> dict:
    """curves: {label: (rounds, heldout_episodes)} -> held-out success vs cumulative labels,
    one line per run with Wilson 95 % bars, round numbers annotated."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    out = {}
    for i, (name, (rounds, n)) in enumerate(curves.items()):
        pts = label_curve(rounds)
        xs = np.array([x for x, _ in pts], dtype=float)
        ys = np.array([y for _, y in pts])
        lo_hi = [wilson_interval(int(round(y * n)), n) for y in ys]
        err = np.array([[y - lo, hi - y] for y, (lo, hi) in zip(ys, lo_hi)]).T
        ax.errorbar(xs / 1e3, 100 * ys, yerr=100 * err, marker="o", capsize=3, label=name,
                    color=f"C{i}")
        for k, (x, y) in enumerate(zip(xs, ys)):
            ax.annotate(f"r{k}", (x / 1e3, 100 * y), textcoords="offset points",
                        xytext=(4, -12), fontsize=8, color=f"C{i}")
        out[name] = [{"labels": int(x), "success": float(y)} for x, y in zip(xs, ys)]
    ax.set_xlabel("cumulative teacher labels (thousands)")
    ax.set_ylabel("held-out settled success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if title:
        ax.set_title(title)
    return {"curves": out, "files": save(fig, stem)}


def _cmd_labels(a):
    curves = {}
    for item in a.runs:
        name, rest = item.split("=", 1)
        path, n = rest.rsplit(":", 1)
        n = int(n)
        rounds = json.loads(Path(path).read_text()).get("rounds")
        if not rounds:
            raise ConfigError(f"runs: {item!r}: {path} has no 'rounds' (a train.py summary or "
                              "a dagger_state.json)")
        curves[name] = (rounds, n)
    return plot_labels(curves, a.out, a.title)


# ---------------------------------------------------------------------------------------------
# RQ6 learning curves
# ---------------------------------------------------------------------------------------------
# the paper's RQ6 plateaus (section "Why model-free RL stalls"), settled success
PAPER_RQ6 = {"N = 1, full plant": 0.742, "N = 2, full plant": 0.468, "N = 2, rigid plant": 0.850}


def plot_rq6(curves: dict, stem, title: str | None = None) -> dict:
    """curves: {label: (points [{frames, success}], episodes per point, paper plateau or None)}
    -> settled success vs frames, Wilson 95 % bands, the paper's plateau as a dashed line in the
    same colour."""
    fig, ax = plt.subplots(figsize=(9.0, 4.0))
    out = {}
    for i, (name, (pts, n, paper)) in enumerate(curves.items()):
        xs = np.array([pt["frames"] for pt in pts], dtype=float)
        ys = np.array([pt["success"] for pt in pts])
        lo_hi = np.array([wilson_interval(int(round(y * n)), n) for y in ys])
        ax.plot(xs / 1e6, 100 * ys, marker="o", ms=3, color=f"C{i}", label=name)
        ax.fill_between(xs / 1e6, 100 * lo_hi[:, 0], 100 * lo_hi[:, 1], color=f"C{i}", alpha=0.15)
        if paper is not None:
            ax.axhline(100 * paper, color=f"C{i}", ls="--", lw=1)
            ax.annotate(f"paper {100 * paper:.1f} %", (0, 100 * paper), textcoords="offset points",
                        xytext=(2, 3), fontsize=8, color=f"C{i}")
        out[name] = {"points": [{"frames": int(x), "success": float(y)} for x, y in zip(xs, ys)],
                     "episodes": n, "paper": paper}
    ax.set_xlabel("env frames (millions)")
    ax.set_ylabel("settled success (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: no curve hidden
    ax.set_title(title or "RQ6: SAC + HER learning curves (dashed: the paper's plateau)")
    return {"curves": out, "files": save(fig, stem)}


def _cmd_rq6(a):
    curves = {}
    for item in a.runs:
        name, path = item.rsplit("=", 1)
        summ = json.loads(Path(path).read_text())
        tr = summ.get("training", summ)
        pts = tr.get("curve")
        if not pts:
            raise ConfigError(f"runs: {item!r}: {path} has no training.curve (a train.py "
                              "algo=sac_her algo.collect=stream summary with algo.eval_every > 0)")
        n = int(a.episodes)
        curves[name] = (pts, n, PAPER_RQ6.get(name))
    return plot_rq6(curves, a.out, a.title)


def _labelled(form: str, numbered: bool = False):
    """A ``check=`` for a list of ``LABEL=PATH`` (``numbered``: ``LABEL=PATH:EPISODES``) items,
    each path an existing file."""
    def check(v) -> str | None:
        for item in v or ():
            item = str(item)
            label, sep, path = item.partition("=") if numbered else item.rpartition("=")
            if numbered:
                path, colon, n = path.rpartition(":")
                sep = sep if colon and n.isdigit() else ""
            if not sep or not label or not path:
                return f"{item!r}: expected {form}"
            if not os.path.isfile(path):
                return f"{item!r}: no such file {path!r}"
        return None
    return check


@dataclass
class LatencyKeys:
    figure: str = key(choices=("latency",), default="latency")
    json: str = key(check=existing_file, default=str(ROOT / "docs" / "latency.json"))
    out: str = key(check=creatable, allowed="an output stem (.png, .pdf)",
                   default=str(FIG_DIR / "latency"))
    metric: str = key(choices=("cpu", "wall"), default="cpu")  # thread CPU time or wall clock
    overwrite: bool = key(default=False)


@dataclass
class HoldKeys:
    figure: str = key(choices=("hold",), default="hold")
    json: Optional[str] = key(null="run the hold test", default=None,
                              allowed="hold_test.py's output (its last stdout line)")
    run: bool = key(default=False)  # run hold_test.py first (writes json)
    arm: str = arm("n3")
    out: str = key(check=creatable, default=str(FIG_DIR / "hold_test"))
    overwrite: bool = key(default=False)


@dataclass
class DistillKeys:
    figure: str = key(choices=("distill",), default="distill")
    summary: Optional[str] = key(check=existing_file, null="stages", default=None,
                                 allowed="a train.py run summary (rounds + evaluation)")
    stages: Optional[str] = key(check=existing_file, null="summary", default=None,
                                allowed="a JSON list of {label, k, n | rate, low, high, collision}")
    round_episodes: Optional[int] = key(ge=1, null="the summary's config.yaml", default=None)
    teacher_k: Optional[int] = key(ge=0, null="no", default=None)
    teacher_n: Optional[int] = key(ge=1, null="no", default=None)
    teacher_rate: Optional[float] = key(ge=0, le=1, null="no", default=None)
    append_summary: list[str] = key(check=_labelled("LABEL=PATH"), default=[],
                                    allowed="a list of LABEL=PATH (train.py runs' final "
                                    "evaluations as stages)")
    teacher_summary: Optional[str] = key(check=existing_file, null="no", default=None)
    paper_n2: bool = key(default=False)
    title: Optional[str] = key(default=None)
    out: str = key(check=creatable, default=str(FIG_DIR / "distill_n2"))
    overwrite: bool = key(default=False)


@dataclass
class LabelsKeys:
    figure: str = key(choices=("labels",), default="labels")
    runs: list[str] = key(length=(1, None), check=_labelled("LABEL=PATH:HELDOUT_EPISODES", True),
                          default=[], allowed="a non-empty list of LABEL=PATH:HELDOUT_EPISODES")
    title: Optional[str] = key(default=None)
    out: str = key(check=creatable, default=str(FIG_DIR / "labels_n2"))
    overwrite: bool = key(default=False)


@dataclass
class RQ6Keys:
    figure: str = key(choices=("rq6",), default="rq6")
    runs: list[str] = key(length=(1, None), check=_labelled("LABEL=PATH"), default=[],
                          allowed="a non-empty list of LABEL=PATH (a LABEL of PAPER_RQ6 draws "
                          "the paper's plateau)")
    episodes: int = key(ge=1, default=200)  # goals per curve point
    title: Optional[str] = key(default=None)
    out: str = key(check=creatable, default=str(FIG_DIR / "rq6_curves"))
    overwrite: bool = key(default=False)


@dataclass
class Rollout3dKeys:
    figure: str = key(choices=("rollout3d",), default="rollout3d")
    policy: str = key(check=existing_file, default=str(ROOT / "models" / "n3_widened_student.onnx"))
    arm: Optional[str] = arm(None, null="the export's N")
    seed: int = key(ge=0, default=1000)
    tries: int = key(ge=1, default=1)  # next seeds tried until one settles
    task: Optional[str] = key(choices=("raw", "narrow", "widened"), null="the export's",
                              default=None)
    snapshots: int = key(ge=1, default=4)
    out: Optional[str] = key(check=creatable, null="outputs/figures/rollout3d_n{N}", default=None)
    overwrite: bool = key(default=False)


COMMANDS = {"latency": (LatencyKeys, _cmd_latency), "hold": (HoldKeys, _cmd_hold),
            "distill": (DistillKeys, _cmd_distill), "labels": (LabelsKeys, _cmd_labels),
            "rq6": (RQ6Keys, _cmd_rq6), "rollout3d": (Rollout3dKeys, _cmd_rollout3d)}


def _check(a: dict) -> None:
    if a["figure"] == "distill":
        if (a["summary"] is None) == (a["stages"] is None):
            raise ConfigError("summary, stages: give one of them (a train.py run summary, or a "
                              "JSON list of stages)")
        if (a["teacher_k"] is None) != (a["teacher_n"] is None):
            raise ConfigError("teacher_k, teacher_n: give both or neither (the teacher's "
                              "settled count and its episodes)")
    if a["figure"] == "hold" and a["json"] and not a["run"] and not Path(a["json"]).exists():
        raise ConfigError(f"json={a['json']!r}: no such file (run=true runs the hold test)")
    if a["out"] is not None:
        refuse_committed(a, "out", *(a["out"] + s for s in (".png", ".pdf")))


def main(argv=None):
    schemas = {k: s for k, (s, _) in COMMANDS.items()}
    cfg = parse(PROG, schemas, argv, __doc__, _check)
    if cfg is None:
        return None
    with refuse_bad_input(PROG):  # what the inputs hold, read before anything is drawn
        res = COMMANDS[cfg["figure"]][1](SimpleNamespace(**cfg))
    print(json.dumps(res, default=str))
    return res


if __name__ == "__main__":
    run_main(main)
