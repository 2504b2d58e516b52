"""Robust students (issue 21): every exported policy under every condition a real arm meets,
scored with ``scripts/evaluate.py``'s own parse / build (the same keys, the same refusals) on
the goal-reaching protocol, 500 goals per seed at the evaluation seeds.

    python scripts/experiments/robust_students.py \\
        --policies models/n2_robust_student.onnx models/n2_dagger_student_small.onnx \\
        --out docs/robust_students_n2.json
    python scripts/experiments/robust_students.py --table docs/robust_students_n2.json

Conditions (``--conditions``, comma-separated; each is ``+``-joined parts):
  nominal        the nominal plant
  payloadX       X kg at the end effector from the start (``payload=X``)
  payloadX@K     the same load picked up at env step K (``payload=X payload_step=K``)
  massX          every mass and inertia times X (``mass_scale=X``)
  noiseS         S times the sensor noise model on what the policy sees (``sensor_noise=S``)
e.g. ``payload0.25+mass1.4``.  Each (policy, condition, seed) is one ``evaluate.py`` run; its
command line is stored with its result, so any row can be reproduced alone.  Runs go to
``--jobs`` worker processes (one thread each: default 2, both cores); the JSON is rewritten
after every run and a rerun with the same ``--out`` skips what it holds (resumable).
``--table JSON`` prints the markdown table of a saved run against the issue's goals (``GOALS``);
``--doc FILE`` writes it between ``<!-- robust_students:<name> -->`` markers there;
``--plot JSON... [--figure PATH]`` draws them (default: beside the first JSON, so a user's own run
does not overwrite the committed figure).
Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from hybridrl.sysinfo import cpu_label  # noqa: E402

# payload0.25@40: a pick-up in the middle of the motion (beyond the list: most episodes
# settle before step 100, about 80 steps in the mean, so that at step 100 meets fewer of them)
DEFAULT_CONDITIONS = ("nominal,payload0.10,payload0.25,payload0.35,mass0.8,mass1.4,mass1.6,"
                      "payload0.25+mass1.4,payload0.25@100,payload0.25@40,payload0.25+noise1")
# issue 21's "Done when": (min settled success %, collisions must be 0) per condition
GOALS = {"nominal": (99.0, False), "payload0.10": (97.0, True), "payload0.25": (97.0, True),
         "payload0.35": (97.0, True), "mass0.8": (97.0, True), "mass1.4": (97.0, True),
         "mass1.6": (97.0, True), "payload0.25+mass1.4": (95.0, False),
         "payload0.25@100": (95.0, False), "payload0.25+noise1": (95.0, False)}
_PART = re.compile(r"(payload)(\d+(?:\.\d*)?)(?:@(\d+))?|(mass)(\d+(?:\.\d*)?)|(noise)(\d+(?:\.\d*)?)")


def condition_keys(name: str) -> list:
    """``payload0.25+mass1.4`` -> evaluate.py keys ``["payload=0.25", "mass_scale=1.4"]``."""
    if name == "nominal":
        return []
    keys = []
    for part in name.split("+"):
        m = _PART.fullmatch(part)
        if m is None:
            raise ValueError(f"condition {name!r}: part {part!r}; allowed: nominal, payloadX, "
                             "payloadX@K, massX, noiseS joined by '+'")
        if m.group(1):
            keys.append(f"payload={m.group(2)}")
            if m.group(3):
                keys.append(f"payload_step={m.group(3)}")
        elif m.group(4):
            keys.append(f"mass_scale={m.group(5)}")
        else:
            keys.append(f"sensor_noise={m.group(7)}")
    return keys


def policy_keys(policy: str) -> list:
    """evaluate.py keys of a policy: a file, or the teacher as ``teacher:ARM:TASK`` (e.g.
    ``teacher:n2:raw``, ``teacher:n3:widened``: the MPC teacher with the goal teacher's
    defaults, conf/teacher/mpc.yaml)."""
    if policy.startswith("teacher"):
        parts = policy.split(":")
        if len(parts) != 3 or parts[0] != "teacher":
            raise ValueError(f"--policies: {policy!r}; allowed: a file or teacher:ARM:TASK "
                             "(e.g. teacher:n2:raw)")
        return ["policy=teacher", f"arm={parts[1]}", f"task={parts[2]}"]
    if not Path(policy).is_file():
        raise ValueError(f"--policies: {policy!r}: no such file")
    return [f"policy={policy}"]


def applies(policy: str, condition: str) -> bool:
    """Whether ``condition`` is run for ``policy``: the teacher reads the plant state, so the
    sensor-noise conditions (noise on what a policy observes) are not its."""
    return not (policy.startswith("teacher") and "noise" in condition)


def _run(policy: str, condition: str, seed: int, episodes: int) -> dict:
    """One evaluate.py run in this worker (one thread)."""
    import torch

    import evaluate as ev
    from hybridrl.eval.protocol import SETTLED, evaluate

    torch.set_num_threads(1)
    argv = [*policy_keys(policy), f"episodes={episodes}", f"seed={seed}",
            *condition_keys(condition)]
    cfg = ev.parse(argv)
    p, plant, task, pol, sampler, env_kwargs, meta = ev.build(cfg)
    t0 = time.perf_counter()
    r = evaluate(pol, plant, episodes=episodes, seed=seed, goal_sampler=sampler,
                 env_kwargs=env_kwargs)
    rec = r.records
    miss = [float(d) for d, o in zip(rec["final_dist"], rec["outcome"]) if o != SETTLED]
    return {"policy": policy, "condition": condition, "seed": seed,
            "command": "python scripts/evaluate.py " + " ".join(argv),
            "wall_s": time.perf_counter() - t0, "meta": meta, **r.summary(),
            "miss_final_dist_mm": [1000.0 * d for d in miss]}


class _InProcess:
    """--jobs 1: the runs one after another in this process, lazily (``submit`` returns an
    object whose ``result()`` runs it)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        return type("_Lazy", (), {"result": lambda _self: fn(*args)})()


def _key(r):
    return (r["policy"], r["condition"], int(r["seed"]))


def pooled(runs: list, policy: str, condition: str) -> dict | None:
    """Seeds pooled: successes, collisions, episodes, Wilson intervals."""
    from hybridrl.eval.metrics import rate

    rs = [r for r in runs if r["policy"] == policy and r["condition"] == condition]
    if not rs:
        return None
    n = sum(r["episodes"] for r in rs)
    s = sum(r["success"]["k"] for r in rs)
    c = sum(r["collision"]["k"] for r in rs)
    miss = sorted(d for r in rs for d in r["miss_final_dist_mm"])
    med = [r["final_distance_mm"]["median"] for r in rs]
    return {"episodes": n, "seeds": sorted(r["seed"] for r in rs), "success": rate(s, n),
            "collision": rate(c, n), "collisions": c,
            "median_final_mm": sum(med) / len(med),
            "miss_mm": [miss[0], miss[len(miss) // 2], miss[-1]] if miss else None,
            "misses": len(miss)}


def _kind(policy: str) -> int:
    """Column order of tables and figures: 0 a robust policy, 1 another file, 2 the teacher."""
    return 2 if policy.startswith("teacher") else (0 if "robust" in Path(policy).name else 1)


def policies(runs: list) -> list:
    """The runs' policies, robust ones first and the teacher last (then in the runs' order)."""
    return sorted(dict.fromkeys(r["policy"] for r in runs), key=_kind)


def table(data: dict) -> str:
    runs = data["runs"]
    pols = policies(runs)
    conds = list(dict.fromkeys(r["condition"] for r in runs))
    goals = any("robust" in Path(p).name for p in pols)  # issue 21's goals: robust policies
    head = ("| condition | " + ("goal | " if goals else "")
            + " | ".join(f"`{Path(p).name}`" for p in pols) + " |")
    lines = [head, "|" + "---|" * (1 + goals + len(pols))]
    for c in conds:
        g = GOALS.get(c)
        gs = "-" if g is None else f">= {g[0]:g} %" + (", 0 coll." if g[1] else "")
        cells = []
        for p in pols:
            q = pooled(runs, p, c)
            if q is None:
                cells.append("-")
                continue
            s = q["success"]
            cell = (f"{100 * s['rate']:.1f} % [{100 * s['low']:.1f}, {100 * s['high']:.1f}]"
                    f", {q['collisions']} coll., median {q['median_final_mm']:.1f} mm")
            if q["miss_mm"]:
                lo, hi, k = q["miss_mm"][0], q["miss_mm"][2], q["misses"]
                cell += (f", 1 miss {lo:.0f} mm" if k == 1 else
                         f", {k} misses {lo:.0f}-{hi:.0f} mm")
            if g is not None and "robust" in Path(p).name:
                ok = 100 * s["rate"] >= g[0] and (q["collisions"] == 0 or not g[1])
                cell = ("" if ok else "**missed:** ") + cell
            cells.append(cell)
        lines.append(f"| {c} | " + (f"{gs} | " if goals else "") + " | ".join(cells) + " |")
    seeds = sorted({r["seed"] for r in runs})
    eps = sorted({r["episodes"] for r in runs})
    cpu = cpu_label(data.get("cpu"))
    lines.append("")
    lines.append(f"Settled success pooled over seeds {', '.join(map(str, seeds))} "
                 f"({'/'.join(map(str, eps))} goals each) with its Wilson 95 % interval, "
                 "collisions, the median final distance to the goal (the mean of the seeds' "
                 "medians), the misses' count and final distance (min-max)"
                 + ("; **missed:** a robust policy below issue 21's goal" if goals else "")
                 + f". From `{data.get('path', '')}` (`robust_students.py --table`), run on "
                 f"{cpu}.")
    return "\n".join(lines)


def latency_table(paths: list) -> str:
    """The per-decision latency of robust exports from ``bench_policy.py``'s JSON files."""
    lines = ["| file | entry | median (us) | p95 (us) | target (us) |", "|---|---|---|---|---|"]
    cpus = set()
    for pth in paths:
        d = json.loads(Path(pth).read_text())
        cpus.add(cpu_label(d.get("cpu")))
        for r in d["bench_policy"]:
            for k, v in r["entries"].items():
                mark = "**" if k == r["best_entry"] else ""
                lines.append(f"| `{Path(r['policy']).name}` | {mark}{k}{mark} | "
                             f"{v['median_us']:.1f} | {v['p95_us']:.1f} | {r['target_us']:g} |")
    lines.append("")
    lines.append(f"One thread, batch 1, at a state 40 steps into an episode at 0.25 kg (the observer "
                 f"running); from {', '.join(f'`{p}`' for p in paths)}, run on "
                 f"{', '.join(sorted(cpus))}; bold: the fastest way to run the file's whole "
                 "decision.")
    for pth in paths:
        for r in json.loads(Path(pth).read_text())["bench_policy"]:
            e = r["entries"]
            ref = next((v for k, v in e.items() if k.startswith("reference: the student's "
                                                                 "folded graph")), None)
            whole = r["best_us"]
            lat = r.get("latency_us")
            line = (f"- `{Path(r['policy']).name}` (target {r['target_us']:g} us): whole decision "
                    f"{whole:.1f} us, **{'met' if r['meets_target'] else 'not met'}**")
            if ref is not None:
                line += (f", {whole / ref['median_us']:.2f}x the plain student's folded ONNX "
                         f"graph in the same run ({ref['median_us']:.1f} us)")
            if lat is not None:
                line += (f"; latency, observation to action with the model step computed ahead, "
                         f"{lat:.1f} us, **{'met' if r['latency_meets_target'] else 'not met'}**")
            lines.append(line + ".")
    return "\n".join(lines)


def teacher_bar_table(data: dict) -> str:
    """The table of ``docs/teacher_n2_conditions.json`` (issue 21 item 4: the N = 2 teacher now,
    and with the paper's options on the same goals, per condition and seed, against the bar)."""
    bar = {"nominal": ">= 97 %"}
    lines = ["| Condition | Seed | Teacher now | 95 % CI | Coll. | Steps | Before (paper's options) "
             "| Coll. | Bar |", "|---|---|---|---|---|---|---|---|---|"]
    causes = data.get("misses_by_cause", {}).get("paper_options", {})
    for cond, rec in data["conditions"].items():
        before = {r["seed"]: r for r in rec["paper_options"]["per_seed"]}
        for r in rec["teacher"]["per_seed"]:
            b = before.get(r["seed"], {})
            why = causes.get(cond, {}).get(str(r["seed"]), {})
            parts = [f"{v} {k.replace('_', ' ').replace('ik rejected', 'IK')}"
                     for k, v in why.items() if v and k in ("ik_rejected", "yaw_limit_cycle")]
            lo, hi = r["wilson95_pct"]
            lines.append(
                f"| {cond} ({r['episodes']}) | {r['seed']} | {r['settled_pct']:.1f} % | "
                f"[{lo:.1f}, {hi:.1f}] | {r['collisions']} | {r['mean_steps_to_settle']:.1f} | "
                f"{b.get('settled_pct', float('nan')):.1f} %"
                + (f" ({', '.join(parts)})" if parts else "")
                + f" | {b.get('collisions', '-')} | {bar.get(cond, '>= 95 %')} |")
    lines.append("")
    lines.append(f"From `{data.get('path', '')}` (`robust_students.py --teacher-bar`), run on "
                 f"{cpu_label(data.get('cpu'))}; bar met: **{data.get('bar_met')}**.")
    return "\n".join(lines)


def plot(paths: list, out: Path) -> list:
    """Settled success per condition, one panel per JSON (arm), one bar per policy with its
    Wilson interval and the collisions written above it; issue 21's goals as ticks.  Writes
    ``out`` .png and .pdf; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    datas = [json.loads(Path(pth).read_text()) for pth in paths]
    fig, axes = plt.subplots(len(datas), 1, figsize=(11, 3.6 * len(datas)), squeeze=False)
    for ax, d, pth in zip(axes[:, 0], datas, paths):
        runs = d["runs"]
        pols = policies(runs)
        conds = list(dict.fromkeys(r["condition"] for r in runs))
        w = 0.8 / len(pols)
        x = np.arange(len(conds))
        for k, pol in enumerate(pols):
            qs = [pooled(runs, pol, c) for c in conds]
            rate_ = np.array([np.nan if q is None else 100 * q["success"]["rate"] for q in qs])
            lo = np.array([0 if q is None else 100 * (q["success"]["rate"] - q["success"]["low"])
                           for q in qs])
            hi = np.array([0 if q is None else 100 * (q["success"]["high"] - q["success"]["rate"])
                           for q in qs])
            xs = x - 0.4 + w * (k + 0.5)
            ax.bar(xs, rate_, w, yerr=[lo, hi], capsize=2, label=Path(pol).stem,
                   color=f"C{_kind(pol)}")
            for xi, q in zip(xs, qs):
                if q is not None and q["collisions"]:
                    ax.text(xi, 101, f"{q['collisions']}c", ha="center", va="bottom",
                            fontsize=6, rotation=90)
        for i, c in enumerate(conds):
            if c in GOALS:
                ax.hlines(GOALS[c][0], i - 0.45, i + 0.45, colors="k", linestyles=":", lw=1)
        ax.set_xticks(x, conds, rotation=20, ha="right", fontsize=8)
        ax.set_ylim(0, 112)
        ax.set_ylabel("settled (%)")
        ax.set_title(f"{Path(pth).stem}: seeds {', '.join(map(str, d.get('seeds', [])))} pooled, "
                     f"{d.get('episodes', '?')} goals per seed; dotted: issue 21's goal; "
                     "Nc: N collisions", fontsize=9)
        ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for f in files:
        fig.savefig(f, dpi=130)
    plt.close(fig)
    return [str(f) for f in files]


def write_doc(doc: Path, name: str, text: str):
    """Replace the block between ``<!-- robust_students:NAME -->`` and
    ``<!-- /robust_students:NAME -->`` in ``doc`` (appended at the end if absent)."""
    a, b = f"<!-- robust_students:{name} -->", f"<!-- /robust_students:{name} -->"
    s = doc.read_text()
    block = f"{a}\n{text}\n{b}"
    if a in s and b in s:
        s = s[:s.index(a)] + block + s[s.index(b) + len(b):]
    else:
        s = s.rstrip("\n") + "\n\n" + block + "\n"
    doc.write_text(s)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policies", nargs="+", default=[])
    ap.add_argument("--conditions", default=DEFAULT_CONDITIONS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[1000, 2000])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", type=Path, help="print the table of a saved run")
    ap.add_argument("--doc", type=Path, help="with --table: write it into this markdown file")
    ap.add_argument("--latency", nargs="+", type=Path,
                    help="bench_policy.py JSON files of robust exports: print (--doc: write) "
                         "their latency table")
    ap.add_argument("--plot", nargs="+", type=Path,
                    help="saved runs (one panel each): draw settled success per condition")
    ap.add_argument("--figure", type=Path, default=None,
                    help="with --plot: the figure's path without suffix (default: beside the "
                         "first JSON)")
    ap.add_argument("--teacher-bar", type=Path,
                    help="docs/teacher_n2_conditions.json: print (--doc: write) its table")
    a = ap.parse_args(argv)
    for src, make in ((a.teacher_bar, teacher_bar_table), (a.table, table)):
        if src is not None:  # a saved JSON's table, printed (--doc: written there too)
            data = json.loads(src.read_text())
            data["path"] = str(src)
            text = make(data)
            if a.doc is not None:
                write_doc(a.doc, src.stem, text)
            print(text)
            return
    if a.plot is not None:
        for pth in a.plot:
            if not pth.is_file():
                ap.error(f"--plot: {str(pth)!r}: no such file")
        files = plot(a.plot, a.figure or a.plot[0].with_suffix(""))
        print(json.dumps({"figure": files}))
        return
    if a.latency is not None:
        text = latency_table(a.latency)
        if a.doc is not None:
            write_doc(a.doc, "latency", text)
        print(text)
        return
    if not a.policies or a.out is None:
        ap.error("--policies and --out are needed (or --table JSON)")
    conds = [c.strip() for c in a.conditions.split(",") if c.strip()]
    try:
        for c in conds:
            condition_keys(c)
        if a.episodes < 1 or a.jobs < 1:
            raise ValueError(f"--episodes {a.episodes} and --jobs {a.jobs} must be >= 1")
        for pth in a.policies:
            policy_keys(pth)
    except ValueError as err:
        ap.error(str(err))
    import evaluate as ev
    from hybridrl.config import ConfigError
    from hybridrl.sysinfo import cpu_info

    # every run's keys checked before any work (evaluate.py's refusals: one line, exit 2)
    for pth in a.policies:
        for c in conds:
            if not applies(pth, c):
                continue
            try:
                ev.parse([*policy_keys(pth), f"episodes={a.episodes}", *condition_keys(c)])
            except ConfigError as err:
                print(f"robust_students.py: {pth} under {c}: {err}", file=sys.stderr)
                raise SystemExit(2) from None
    data = {"runs": []}
    if a.out.exists():
        data = json.loads(a.out.read_text())
    done = {_key(r) for r in data["runs"]}
    todo = [(p, c, s) for p in a.policies for c in conds for s in a.seeds
            if (p, c, s) not in done and applies(p, c)]
    data.update(cpu=cpu_info(), episodes=a.episodes, seeds=a.seeds,
                command="python scripts/experiments/robust_students.py " + " ".join(
                    sys.argv[1:] if argv is None else argv))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.jobs) if a.jobs > 1 else _InProcess() as pool, \
            tqdm(total=len(todo), desc="robust_students", unit="run", file=sys.stderr) as bar:
        futs = {pool.submit(_run, p, c, s, a.episodes): (p, c, s) for p, c, s in todo}
        for f in (as_completed(futs) if a.jobs > 1 else futs):
            r = f.result()
            data["runs"].append(r)
            data["runs"].sort(key=lambda r: (a.policies.index(r["policy"])
                                             if r["policy"] in a.policies else 99,
                                             conds.index(r["condition"])
                                             if r["condition"] in conds else 99, r["seed"]))
            tmp = a.out.with_suffix(".tmp")
            tmp.write_text(json.dumps(data, indent=1, default=float))
            tmp.replace(a.out)
            bar.set_postfix_str(f"{Path(r['policy']).stem} {r['condition']} {r['seed']}: "
                                f"{100 * r['success']['rate']:.1f} %")
            bar.update()
    data["wall_s"] = time.perf_counter() - t0
    data["path"] = str(a.out)
    print(table(data), file=sys.stderr)
    print(json.dumps({"out": str(a.out), "runs": len(data["runs"]), "wall_s": data["wall_s"]}))


if __name__ == "__main__":
    main()
