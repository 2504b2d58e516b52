"""The docs' tables and figures, generated from the committed JSON run summaries.

A markdown file carries generated blocks between ``<!-- report:NAME -->`` and
``<!-- /report:NAME -->``; ``BLOCKS[NAME](root)`` returns the block's text from the JSON files
under ``root`` (the repository).  ``render(root)`` gives every doc's text with its blocks
regenerated; ``scripts/report.py`` writes them (``make report``) or, with ``--check``, fails on any
block that differs from its data, so a figure cannot drift from its source (``tests/test_report.py``).

Figures: ``FIGURES[stem]`` names the JSON (or model) files a committed figure is drawn from and
the command that draws it.  ``scripts/report.py --figures`` runs the commands and stamps each
PNG with the SHA-256 of its sources (a PNG text chunk, ``hybridrl-sources``); the check fails
on a figure whose stamp differs from its sources today (drawn from other data, or not redrawn
after the data changed).  Pixels are not compared: they depend on matplotlib's version and fonts.

Numbers of the paper come from ``docs/paper.json`` (each with its line in the paper's source);
numbers of ours only from run JSON files.  Nothing here prints.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from pathlib import Path

from hybridrl.sysinfo import cpu_label

MARK = re.compile(r"<!-- report:([\w.-]+) -->\n(.*?)<!-- /report:\1 -->", re.S)
DOCS = ("README.md", "models/README.md", "docs/results.md", "CHANGELOG.md")


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def _load(root: Path, rel: str) -> dict:
    return json.loads((Path(root) / rel).read_text())


def _paper(root: Path, key: str) -> float:
    return _load(root, "docs/paper.json")["figures"][key]["value"]


def _rate(k: int, n: int) -> dict:
    from hybridrl.eval.metrics import rate

    return rate(k, n)


def _pct(x: float, nd: int = 1) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.{nd}f} %"


def _ci(r: dict) -> str:
    return f"[{100 * r['low']:.1f}, {100 * r['high']:.1f}]"


def _cpu(d: dict | None) -> str:
    """The CPU of a JSON record; files written before the CPU stamp say so."""
    lab = cpu_label(d)
    return "not recorded" if lab == "?" else lab


def _minsec(s: float | None) -> str:
    if s is None:
        return "-"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec:02d} s"


def _table(head: list, rows: list) -> list:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + [
        "| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def _eval_pool(ev: dict, who: str = "student") -> tuple:
    """A train.py / evaluate.py evaluation dict {who_seedS: {...}} -> (per-seed rates, pooled
    success, collisions, episodes, mean steps per seed)."""
    keys = sorted(k for k in ev if k.startswith(f"{who}_seed"))
    if not keys:
        return None
    per = [ev[k]["success"] for k in keys]
    k_s = sum(p["k"] for p in per)
    n = sum(p["n"] for p in per)
    coll = sum(ev[k]["collision"]["k"] for k in keys)
    steps = [ev[k].get("mean_steps_to_settle") for k in keys]
    return [p["rate"] for p in per], _rate(k_s, n), coll, n, steps, [int(k.split("seed")[1]) for k in keys]


def _fit_precision(summary: dict) -> str:
    precs = {r.get("fit", {}).get("precision") for r in summary.get("rounds", []) if r.get("fit")}
    precs.discard(None)
    return "/".join(sorted(precs)) or "-"


# ---------------------------------------------------------------------------------------------
# the committed students
# ---------------------------------------------------------------------------------------------
# (file stem, arm and task as a reader says it, the paper's figure for the same task or None)
STUDENTS = (
    ("n2_dagger_student", "N = 2, raw goals", "student_n2_dagger"),
    ("n2_dagger_student_small", "N = 2, raw goals", "student_n2_dagger"),
    ("n3_widened_student", "N = 3, widened task", "student_n3_widened"),
    ("n3_narrow_student", "N = 3, narrow task", "student_n3_narrow"),
    ("n3_widened_student_small", "N = 3, widened task", "student_n3_widened"),
    ("sac_her_n1", "N = 1, raw goals, SAC + HER", "sac_her_n1"),
    ("sac_her_n1_rigid", "N = 1, rigid plant, SAC + HER", None),
    ("sac_her_n2", "N = 2, raw goals, SAC + HER", "sac_her_n2_plateau"),
    ("sac_her_n2_rigid", "N = 2, rigid plant, SAC + HER", "sac_her_n2_rigid"),
)
# quantized / folded files: (file, its quantize.py summary, the variant row in it)
QUANTIZED = (
    ("n2_dagger_student_small_fp32_folded.onnx", "docs/run_summaries/quantize_n2_small.json",
     "fp32_folded"),
    ("n3_widened_student_int8.onnx", "docs/run_summaries/quantize_n3_widened.json",
     "int8_dynamic_inner"),
    ("n3_widened_student_small_int8.onnx", "docs/run_summaries/quantize_n3_widened_small.json",
     "int8_dynamic_inner"),
)


def _widths(root: Path, stem: str) -> str:
    side = Path(root) / "models" / f"{stem}.json"
    if not side.is_file():
        return "-"
    net = json.loads(side.read_text()).get("network", {})
    w = net.get("widths") or net.get("hidden")
    enc = net.get("encode")
    return (f"{list(w)}" if w else "-") + (" sin/cos" if enc and enc != "none" else "")


def students(root: Path) -> str:
    rows = []
    for stem, what, paper in STUDENTS:
        s = _load(root, f"models/{stem}.run.json")
        per, pool, coll, n, _, seeds = _eval_pool(s["evaluation"])
        teach = _eval_pool(s["evaluation"], "teacher")
        rows.append([f"`{stem}`", what, _widths(root, stem),
                     " / ".join(_pct(r) for r in per), f"**{_pct(pool['rate'])}** {_ci(pool)}",
                     f"{coll} of {n}", _pct(teach[1]["rate"]) if teach else "-",
                     f"{_paper(root, paper):.1f} %" if paper else "-"])
    for name, src, var in QUANTIZED:
        q = _load(root, src)
        r = q["rows"][var]
        pool, coll = r["pooled_success"], r["pooled_collision"]
        rows.append([f"`{name}`", f"N = {q['n']}, {q['task']} ({var})", "as its source",
                     " / ".join(_pct(v["success"]["rate"]) for _, v in sorted(r["seeds"].items())),
                     f"**{_pct(pool['rate'])}** {_ci(pool)}", f"{coll['k']} of {coll['n']}",
                     "-", "-"])
    out = _table(["file", "arm, task", "network", "seeds 1000 / 2000", "pooled (95 % CI)",
                  "collisions", "teacher, same goals", "paper"], rows)
    out += ["", "Settled success on 500 goals per evaluation seed (10 mm, 20 steps in tolerance), "
            "from each file's `models/<name>.run.json` (the run's final evaluation of the export; "
            "quantized files: their `scripts/quantize.py` summary in `docs/run_summaries/`); "
            "paper: `docs/paper.json`."]
    return "\n".join(out)


def headline(root: Path) -> str:
    """README's short table: the main students beside the paper and their teacher."""
    rows = []
    for stem, what, paper in (STUDENTS[0], STUDENTS[2], STUDENTS[3], STUDENTS[7]):
        s = _load(root, f"models/{stem}.run.json")
        _, pool, coll, n, _, _ = _eval_pool(s["evaluation"])
        rows.append([what, f"`models/{stem}`", f"**{_pct(pool['rate'])}**", f"{coll} of {n}",
                     f"{_paper(root, paper):.1f} %"])
    for arm, src in ((2, "docs/robust_students_n2.json"), (3, "docs/robust_students_n3.json")):
        d = _load(root, src)
        pol = next(p for p in robust_policies(d["runs"]) if "robust" in Path(p).name)
        for cond in ("payload0.25",):
            q = robust_pooled(d["runs"], pol, cond)
            plain = next(p for p in robust_policies(d["runs"]) if _kind(p) == 1)
            qp = robust_pooled(d["runs"], plain, cond)
            rows.append([f"N = {arm}, 0.25 kg payload (the plain student: {_pct(qp['success']['rate'])})",
                         f"`models/{Path(pol).stem}`", f"**{_pct(q['success']['rate'])}**",
                         f"{q['collisions']} of {q['episodes']}", "-"])
    out = _table(["task", "policy", "settled", "collisions", "paper"], rows)
    out += ["", "500 goals per seed at seeds 1000 and 2000, pooled; from `models/*.run.json` and "
            "`docs/robust_students_n*.json` (`python scripts/report.py` writes this table)."]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# pipelines and their wall times
# ---------------------------------------------------------------------------------------------
MAKE_RUNS = ("docs/run_summaries/make_run_default.json", "docs/run_summaries/make_run_avx2.json")


def make_run(root: Path) -> str:
    rows = []
    for src in MAKE_RUNS:
        if not (Path(root) / src).is_file():
            continue
        s = _load(root, src)
        ev = s["evaluation"]
        _, pool, coll, n, _, seeds = _eval_pool(ev)
        teach = _eval_pool(ev, "teacher")
        wall = s.get("wall_seconds") or s.get("train_seconds")
        rows.append([_cpu(s.get("cpu")), _fit_precision(s),
                     f"**{_pct(pool['rate'])}** {_ci(pool)}", f"{coll}",
                     _pct(teach[1]["rate"]) if teach else "-", f"**{_minsec(wall)}**",
                     f"`{src}`"])
    out = _table(["CPU", "fit precision", f"student, settled ({n} goals, seed {seeds[0]})",
                  "coll.", "teacher, same goals", "wall time, whole pipeline", "summary"], rows)
    out += ["", "`make run` from a fresh clone (`scripts/train.py algo=dagger`, the default "
            "profile); goal: >= 85 % in <= 15 min on a 2-core machine.  A summary without a CPU "
            "record (`make_run_default.json`) predates the CPU stamp and the teacher's "
            "disturbance observer (issue 14): its teacher is not today's."]
    return "\n".join(out)


# (label, run summary, held-out episodes per round is in the summary)
PIPELINES = (
    ("N = 2, raw, training seed 0 (`n2_dagger_student`)", "models/n2_dagger_student.run.json"),
    ("N = 2, raw, training seed 1", "docs/run_summaries/n2_dart_seed1_run.json"),
    ("N = 3, narrow, training seed 0 (`n3_narrow_student`)", "models/n3_narrow_student.run.json"),
    ("N = 3, narrow, training seed 1", "docs/run_summaries/n3_narrow_dart_seed1_run.json"),
    ("N = 3, widened, training seed 1", "docs/run_summaries/n3_widened_dart_seed1_run.json"),
)


def pipelines(root: Path) -> str:
    rows = []
    for label, src in PIPELINES:
        s = _load(root, src)
        _, pool, coll, n, _, _ = _eval_pool(s["evaluation"])
        wall = s.get("wall_seconds")
        rows.append([label, f"{s.get('labelled', 0) + (s.get('demos') or {}).get('transitions', 0):,}"
                     if isinstance(s.get("demos"), dict) else f"{s.get('aggregate', '-'):,}",
                     _fit_precision(s), f"{_pct(pool['rate'])} {_ci(pool)}", f"{coll} of {n}",
                     _minsec(wall), _cpu(s.get("cpu")), f"`{src}`"])
    out = _table(["run (`profile=paper`)", "samples fitted", "fit", "settled (seeds pooled)",
                  "coll.", "wall time, one command", "CPU", "summary"], rows)
    out += ["", "Each from an empty run directory (3,400 fresh-solve DART demonstrations, the fit, "
            "the stopping rule's rounds, the final evaluation and the export).  Goals: N = 2 "
            "<= 60 min, N = 3 <= 150 min.  The bf16 fits ran on Intel Xeon (AMX) machines; "
            "\"not recorded\": the summary predates the CPU stamp."]
    return "\n".join(out)


# the AVX2 bound: each pipeline's fits at the AVX2 CPU's measured fp32 throughput, the rest
# scaled by the two make runs' ratio of non-fit time (issue 22 item 3)
FIT_BENCH_AVX2 = {2: "docs/bench_fit_n2_zen3.json", 3: "docs/bench_fit_n3_zen3.json"}
GOAL_MIN = {2: 60, 3: 150}


def _fit_seconds(s: dict, rate: float | None = None) -> float:
    """Seconds a run's fits took (or would take at ``rate`` samples/s): train samples x epochs
    over the fit's measured throughput, summed over its rounds."""
    return sum(r["fit"]["train_samples"] * r["fit"]["epochs"] / (rate or r["fit"]["samples_per_s"])
               for r in s.get("rounds", []) if r.get("fit"))


def pipeline_bound(root: Path) -> str:
    intel, avx2 = (_load(root, src) for src in MAKE_RUNS)
    factor = ((avx2["wall_seconds"] - _fit_seconds(avx2))
              / (intel["wall_seconds"] - _fit_seconds(intel)))
    rows, cpu = [], _cpu(avx2.get("cpu"))
    for label, src in PIPELINES:
        s = _load(root, src)
        n = int(s["arm"])
        fb = _load(root, FIT_BENCH_AVX2[n])
        rate = fb["fp32_samples_per_s"]
        fit_i, wall = _fit_seconds(s), s["wall_seconds"]
        fit_a = _fit_seconds(s, rate)
        est = (wall - fit_i) * factor + fit_a
        rows.append([label, _minsec(wall), f"{100 * fit_i / wall:.0f} %",
                     f"{rate:,.0f} ({fb['widths']})", _minsec(fit_a), _minsec(est),
                     f"{GOAL_MIN[n]} min", "**within**" if est <= 60 * GOAL_MIN[n] else "over"])
    out = _table(["pipeline", "wall time (Intel, bf16 fits)", "fit share", f"fp32 fit, samples/s "
                  f"on {cpu}, 2 threads", "its fits there", "bound there", "goal", ""], rows)
    out += ["", f"An estimate from measurements, not a run: each pipeline's fits (train samples x "
            f"epochs, from its summary) at the fp32 throughput `scripts/bench_fit.py threads=[2] "
            f"precisions=[fp32]` measured on {cpu} (`{FIT_BENCH_AVX2[2]}`, `{FIT_BENCH_AVX2[3]}`), "
            f"plus the rest of its wall time (demonstrations, labels, rollouts, evaluation) times "
            f"{factor:.2f}, the ratio of the two `make run`s' non-fit time above (the same profile "
            "on both CPUs; the Intel run predates the teacher's observer, so the ratio also "
            "carries the observer's cost and overstates the CPU's share)."]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# robust students (issue 21): the tables of scripts/experiments/robust_students.py
# ---------------------------------------------------------------------------------------------
# issue 21's "Done when": (min settled success %, collisions must be 0) per condition
# (min settled %, collisions must be 0): issue 21's success goals; issue 31 asks for 0
# collisions in every one of them and in the conditions past them (success as it comes out)
GOALS = {"nominal": (99.0, True), "payload0.10": (97.0, True), "payload0.25": (97.0, True),
         "payload0.35": (97.0, True), "mass0.8": (97.0, True), "mass1.4": (97.0, True),
         "mass1.6": (97.0, True), "payload0.25+mass1.4": (95.0, True),
         "payload0.25@100": (95.0, True), "payload0.25+noise1": (95.0, True),
         "payload0.45": (0.0, True), "payload0.35+mass1.6": (0.0, True)}


def robust_pooled(runs: list, policy: str, condition: str) -> dict | None:
    """Seeds pooled: successes, collisions, episodes, Wilson intervals."""
    rs = [r for r in runs if r["policy"] == policy and r["condition"] == condition]
    if not rs:
        return None
    n = sum(r["episodes"] for r in rs)
    s = sum(r["success"]["k"] for r in rs)
    c = sum(r["collision"]["k"] for r in rs)
    miss = sorted(d for r in rs for d in r["miss_final_dist_mm"])
    med = [r["final_distance_mm"]["median"] for r in rs]
    return {"episodes": n, "seeds": sorted(r["seed"] for r in rs), "success": _rate(s, n),
            "collision": _rate(c, n), "collisions": c,
            "median_final_mm": sum(med) / len(med),
            "miss_mm": [miss[0], miss[len(miss) // 2], miss[-1]] if miss else None,
            "misses": len(miss)}


def _kind(policy: str) -> int:
    """Column order of tables and figures: 0 a robust policy, 1 another file, 2 the teacher."""
    return 2 if policy.startswith("teacher") else (0 if "robust" in Path(policy).name else 1)


def robust_policies(runs: list) -> list:
    """The runs' policies, robust ones first and the teacher last (then in the runs' order)."""
    return sorted(dict.fromkeys(r["policy"] for r in runs), key=_kind)


def robust_table(data: dict) -> str:
    runs = data["runs"]
    pols = robust_policies(runs)
    conds = list(dict.fromkeys(r["condition"] for r in runs))
    goals = any("robust" in Path(p).name for p in pols)  # issue 21's goals: robust policies
    head = ("| condition | " + ("goal | " if goals else "")
            + " | ".join(f"`{Path(p).name}`" for p in pols) + " |")
    lines = [head, "|" + "---|" * (1 + goals + len(pols))]
    for c in conds:
        g = GOALS.get(c)
        gs = "-" if g is None else ", ".join(([f">= {g[0]:g} %"] if g[0] > 0 else [])
                                             + (["0 coll."] if g[1] else []))
        cells = []
        for p in pols:
            q = robust_pooled(runs, p, c)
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
    lines.append("")
    lines.append(f"Settled success pooled over seeds {', '.join(map(str, seeds))} "
                 f"({'/'.join(map(str, eps))} goals each) with its Wilson 95 % interval, "
                 "collisions, the median final distance to the goal (the mean of the seeds' "
                 "medians), the misses' count and final distance (min-max)"
                 + ("; **missed:** a robust policy below issue 21's success goal or with a "
                    "collision (issue 31)" if goals else "")
                 + f". From `{data.get('path', '')}` (`robust_students.py table=JSON`), run on "
                 f"{cpu_label(data.get('cpu'))}.")
    return "\n".join(lines)


def robust_latency_table(paths: list) -> str:
    """The per-decision latency of robust exports from ``bench_policy.py``'s JSON files: every
    entry timed in the same run (the file, its step-observer reference, the numba runtime, the
    student alone, the MPC teacher), with the graphs' node counts and the ratios."""
    lines = ["| file | entry | median (us) | p95 (us) |", "|---|---|---|---|"]
    cpus = set()
    notes = []
    for pth in paths:
        d = json.loads(Path(pth).read_text())
        cpus.add(cpu_label(d.get("cpu")))
        for r in d["bench_policy"]:
            f = Path(r["policy"]).name
            for k, v in r["entries"].items():
                lines.append(f"| `{f}` | {k} | {v['median_us']:.1f} | {v['p95_us']:.1f} |")
            t = r.get("teacher_decision")
            if t:
                lines.append(f"| `{f}` | the MPC teacher's decision (same run) | "
                             f"{t['median_us']:.1f} | {t['p95_us']:.1f} |")
                lines.append(f"| `{f}` | its outer QP solve (PIQP) | "
                             f"{t['qp_solve']['median_us']:.1f} | {t['qp_solve']['p95_us']:.1f} |")
            one = r.get("onnx_us", r.get("best_us"))
            g = r.get("graphs", {})
            line = (f"- `{f}`: one decision in ONNX Runtime **{one:.1f} us** (target "
                    f"{r['target_us']:g} us: **{'met' if r['meets_target'] else 'not met'}**)")
            if g:
                line += "; graphs " + ", ".join(f"`{k}` {v['nodes']} nodes ({v['nodes_optimized']} "
                                                 "as ONNX Runtime optimizes it)"
                                                 for k, v in g.items())
            ref = next((v["median_us"] for k, v in r["entries"].items()
                        if k.startswith("reference: the student's folded graph")), None)
            if ref:
                line += f"; {one / ref:.2f}x the student's own folded graph in the same run"
            if r.get("ratios"):
                line += "; ratios " + ", ".join(f"{k} {v:.1f}x" for k, v in r["ratios"].items())
            notes.append(line + ".")
    lines.append("")
    lines.append(f"One thread, at a state 40 steps into an episode at 0.25 kg (the observer "
                 f"running), every row of a file timed in the same run, interleaved; from "
                 f"{', '.join(f'`{p}`' for p in paths)}, run on {', '.join(sorted(cpus))}.")
    return "\n".join(lines + notes)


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
    lines.append(f"From `{data.get('path', '')}` (`robust_students.py teacher_bar=JSON`), run on "
                 f"{cpu_label(data.get('cpu'))}; bar met: **{data.get('bar_met')}**.")
    return "\n".join(lines)


def _robust_block(rel: str, fn=robust_table):
    def block(root: Path) -> str:
        data = _load(root, rel)
        data["path"] = rel
        return fn(data)
    block.__doc__ = f"the table of `{rel}`"
    return block


# ---------------------------------------------------------------------------------------------
# plant, controllers, teacher
# ---------------------------------------------------------------------------------------------
# Intel Xeon (AMX), AMD EPYC Zen 1 (AVX2), AMD EPYC Zen 3 (AVX2)
PLANT_RUNS = ("docs/bench_env_issue12.json", "docs/bench_env_avx2.json", "docs/bench_env_zen3.json")


def plant_speed(root: Path) -> str:
    rows = []
    for src in PLANT_RUNS:
        d = _load(root, src)
        cpu = _cpu(d.get("cpu"))
        if cpu == "not recorded":
            cpu = "not recorded (an Intel Xeon with AMX, by the issue 22 record)"
        mj = d["mujoco_rigid_steps_per_s"]
        for key, label in (("plant_eager", "eager `step`"), ("plant", "`compiled_step`")):
            sps = d[f"{key}_steps_per_s"]
            # before the bench's fix: 4-step blocks, the eager step's blocks interleaved
            method = (f"{d['block_steps']} steps, own pass" if "block_steps" in d
                      else "4 steps, interleaved with eager")
            rows.append([cpu, d["threads"], label, method, f"{sps:,.0f}",
                         f"{d.get(f'{key}_cpu_us_per_step', float('nan')):.1f}",
                         f"**{sps / mj:.2f}x**", f"{mj:,.0f} (MuJoCo {d['mujoco_version']})",
                         f"`{src}`"])
    out = _table(["CPU", "threads", "path", "timed blocks", "env steps/s (N = 3, B = 4096)",
                  "CPU us per step",
                  "vs MuJoCo, same run", "MuJoCo rigid chain, steps/s", "source"], rows)
    out += ["", "`python scripts/bench_env.py arm=n3 batch=4096 threads=T env=false`; MuJoCo "
            "steps the rigid chain alone (5 x 1 ms Euler per env step), the plant the whole "
            "coupled model (20 substeps per 5 ms).  Goal: >= 2x MuJoCo and >= 200k env steps/s.  "
            "*Timed blocks*: env steps per timed block and whether each plant step had its own "
            "pass against MuJoCo; the older runs' 4-step blocks interleaved with the eager step "
            "kept the compiled step at ~1.5 of 2 cores (`plant_cpu_per_wall` in the JSON)."]
    return "\n".join(out)


MPC_RUNS = ("docs/run_summaries/bench_mpc_n3_quiet_scalar.json",
            "docs/run_summaries/bench_mpc_n3_quiet_scalar_rerun.json",
            "docs/bench_mpc_avx2/bench_mpc_n3.json", "docs/bench_mpc_zen3/bench_mpc_n3.json",
            "docs/bench_mpc_zen3_long/bench_mpc_n3.json")


def mpc_latency(root: Path) -> str:
    rows, refs = [], []
    for src in MPC_RUNS:
        d = _load(root, src)
        c = d["cached"]
        cpu = _cpu(d.get("cpu"))
        if cpu == "not recorded":
            cpu = "not recorded (an Intel Xeon with AMX, by the issue 22 record)"
        met = c["median_ms"] <= 0.6 and c["p95_ms"] <= 1.0
        # PIQP's own absolute duality-gap tolerance unless the run's settings changed it
        gap = (d.get("solver_settings") or {}).get("eps_duality_gap_abs", _gap_piqp())
        rows.append([cpu, _sci(gap), f"{c['median_ms']:.3f}", f"{c['p95_ms']:.3f}",
                     f"{c['piqp_solve']['median_ms']:.3f}", f"{c['python_overhead']['median_ms']:.3f}",
                     f"{c['iterations_median']:.0f}", "met" if met else "**not met**",
                     f"`{src}`"])
        for ref in d.get("references", []):
            refs.append(
                f"`{src}` ({cpu}) also replays its {d['replay_warm']['n']} hot-path problems back "
                f"to back, interleaved with the same replay under {_settings_text(ref['settings'])}: "
                f"median {d['replay_warm']['median_ms']:.3f} ms against "
                f"{ref['replay_warm']['median_ms']:.3f} ms ({ref['ratio_median']:.2f}x), mean "
                f"iterations {ref['iterations_mean_current']:.2f} against "
                f"{ref['iterations_mean']:.2f}, first inputs within "
                f"{ref['max_abs_du0_diff']['torque_Nm']:.0e} N m and "
                f"{ref['max_abs_du0_diff']['pressure_Pa']:.0e} Pa of each other, "
                f"{ref['failures']} failed.")
    out = _table(["CPU", "duality-gap tol. (abs)", "cached solve median (ms)", "p95 (ms)",
                  "of which PIQP solve", "Python", "iterations", "goal 0.6 / 1.0 ms", "source"],
                 rows)
    out += ["", "`python scripts/bench_mpc.py arm=n3` (one thread, 12 episodes of 200 steps, the "
            "outer QP every 20 ms; wall clock; the paper's CVXPY solve takes 34-118 ms at N = 2); "
            "`docs/bench_mpc_zen3_long` is `solves=3000` (60 episodes), whose median spans about "
            "five times as long a stretch of a shared machine's noise. "
            f"The controller's absolute duality-gap tolerance is {_sci(_gap_now())} since issue 22 "
            f"(PIQP's default {_sci(_gap_piqp())} before; `teachers.mpc.DEFAULT_SOLVER_SETTINGS`)."]
    for r in refs:
        out += ["", r]
    return "\n".join(out)


def _sci(x: float) -> str:
    """1e-06 -> 1e-6."""
    m, e = f"{x:.0e}".split("e")
    return f"{m}e{int(e)}"


def _gap_now() -> float:
    from hybridrl.teachers.mpc import DEFAULT_SOLVER_SETTINGS

    return DEFAULT_SOLVER_SETTINGS["eps_duality_gap_abs"]


def _gap_piqp() -> float:
    """PIQP's own default absolute duality-gap tolerance (what a run without the key used)."""
    import piqp

    return piqp.SparseSolver().settings.eps_duality_gap_abs


def _settings_text(settings: dict) -> str:
    """PIQP settings as ``a=1, b=2``; a missing duality-gap tolerance is PIQP's default."""
    txt = ", ".join(f"{k}={v}" for k, v in settings.items())
    if "eps_duality_gap_abs" not in settings:
        txt += f", eps_duality_gap_abs={_sci(_gap_piqp())} (PIQP's default)"
    return txt


def teacher_n3(root: Path) -> str:
    d = _load(root, "docs/teacher_eval.json")
    return "\n".join(d["table"] + ["", "From `docs/teacher_eval.json` "
                                   "(`scripts/experiments/teacher_eval.py cases=[n3:widened,"
                                   "n3:narrow] episodes=500 seeds=[1000,2000]`)."])


def _table_md(rel: str, caption: str):
    def block(root: Path) -> str:
        return _load(root, rel)["table_md"].rstrip("\n") + f"\n\nFrom `{rel}`{caption}."
    return block


# ---------------------------------------------------------------------------------------------
# RL, latency, exports
# ---------------------------------------------------------------------------------------------
RQ6 = (("N = 1, full plant", "docs/run_summaries/rq6_sac_her_n1_full_norm2M.json", "sac_her_n1"),
       ("N = 1, rigid plant", "docs/run_summaries/rq6_sac_her_n1_rigid_norm2M.json", None),
       ("N = 2, full plant", "docs/run_summaries/rq6_sac_her_n2_full_norm10M.json",
        "sac_her_n2_plateau"),
       ("N = 2, rigid plant", "docs/run_summaries/rq6_sac_her_n2_rigid_norm10M.json",
        "sac_her_n2_rigid"))


def rq6(root: Path) -> str:
    rows = []
    for label, src, paper in RQ6:
        s = _load(root, src)
        tr = s["training"]
        curve = tr.get("curve", [])
        best = max(curve, key=lambda p: p["success"]) if curve else None
        ev = _eval_pool(s.get("evaluation", {}))
        rows.append([label, f"{tr['frames'] / 1e6:.2f}M",
                     f"{_pct(best['success'])} at {best['frames'] / 1e6:.2f}M" if best else "-",
                     f"{_pct(ev[1]['rate'])} {_ci(ev[1])}" if ev else "-",
                     _minsec(tr.get("wall_s")), f"{_paper(root, paper):.1f} %" if paper else "-",
                     f"`{src}`"])
    out = _table(["arm", "frames", "best curve point (200 goals)", "final evaluation (2 x 500)",
                  "training wall time", "paper", "summary"], rows)
    out += ["", "SAC + HER on 256 lock-step envs (`algo.collect=stream`, one thread); the "
            "paper's figure is its plateau."]
    return "\n".join(out)


def latency(root: Path) -> str:
    d = _load(root, "docs/latency.json")
    keep = ("pid", "lqr", "mpc_cached", "student_onnx", "student_recommended")
    rows = []
    for r in d["rows"]:
        if r["key"] not in keep:
            continue
        rows.append([r["n"], r["label"], f"{r.get('cpu_median_ms', r['median_ms']):.4f}",
                     f"{r.get('cpu_p95_ms', r['p95_ms']):.4f}", r.get("what", "")])
    out = _table(["N", "method", "median (ms, thread CPU)", "p95 (ms)", "what"], rows)
    m = d.get("machine", {})
    out += ["", f"`{d['command'].strip()}`, one thread; from `docs/latency.json` (CPU: "
            f"{_cpu(d.get('cpu'))}; {m.get('note', '')})."]
    return "\n".join(out)


def quantized(root: Path) -> str:
    rows = []
    for _, src, _ in QUANTIZED:
        q = _load(root, src)
        fl = q["rows"]["float"]
        for var, r in q["rows"].items():
            t = r.get("timing_one_thread", {})
            rows.append([f"`{Path(q['config']['policy']).name}`", var,
                         f"{r['bytes'] / 1e6:.2f}", f"{r['action_diff_max']:.3f}",
                         f"{t.get('median_us', float('nan')):.1f}",
                         f"{fl['timing_one_thread']['median_us'] / t['median_us']:.2f}x" if t else "-",
                         f"{_pct(r['pooled_success']['rate'])} {_ci(r['pooled_success'])}",
                         r["pooled_collision"]["k"],
                         "**recommended**" if var == q.get("recommended") else ""])
    out = _table(["source", "variant", "MB", "max action diff vs fp32", "median us (1 thread)",
                  "speed vs fp32", "settled (2 x 500)", "coll.", ""], rows)
    out += ["", "`python scripts/quantize.py policy=...` (summaries in `docs/run_summaries/quantize_*.json`, "
            "CPU not recorded in them: Intel Xeon with AMX machines); the AVX2 re-score is the "
            "next table."]
    return "\n".join(out)



# ---------------------------------------------------------------------------------------------
# calibration, coupling, stages, history students, offline RL
# ---------------------------------------------------------------------------------------------
# (key in model_report.py's JSON, what, unit scale, unit, format)
CALIBRATION = (
    ("hysteresis_loss", "hysteresis loss (alpha 0.985, beta 50, n 1)", 100, "%", ".2f"),
    ("dPdot_dLdot_Pa_per_m", "dP'/dL' at home", 1, "Pa/m", ",.0f"),
    ("dPdot_dP_at_rest", "dP'/dP at L' = 0", 1, "", ".3g"),
    ("bellows_mode_hz", "bellows' lightly damped mode at home", 1, "Hz", ".3f"),
    ("fastest_mode_rad_s", "fastest mode of the full linearization", 1, "rad/s", ".1f"),
    ("coupling_bellows_bellows_median", "bellows-bellows coupling median", 1, "", ".3f"),
    ("coupling_bellows_bellows_min", "bellows-bellows coupling min", 1, "", ".3g"),
    ("coupling_joint_joint_median", "joint-joint coupling median", 1, "", ".3f"),
    ("coupling_cross_class_median", "cross-class coupling median", 1, "", ".3f"),
    ("coupling_yaw_joint_mean", "per-joint mean, yaw", 1, "", ".3f"),
    ("coupling_pitch_joint_mean", "per-joint mean, pitch", 1, "", ".3f"),
    ("worst_case_holding_pressure_kpa", "worst-case holding pressure", 1, "kPa", ".2f"),
)


def calibration(root: Path) -> str:
    d = _load(root, "docs/model_report_n3.json")
    paper = d.get("paper", {})
    rows = []
    for key, what, scale, unit, fmt in CALIBRATION:
        if key not in d:
            continue
        ours = d[key]
        p = paper.get(key)
        rows.append([what, "-" if p is None else f"{scale * p:{fmt}} {unit}".strip(),
                     "-" if ours is None else f"{scale * ours:{fmt}} {unit}".strip()])
    out = _table(["figure (N = 3)", "paper", "ours"], rows)
    out += ["", f"From `docs/model_report_n3.json` (`{d.get('command', 'python scripts/model_report.py arm=n3')}`, "
            f"{d.get('configs', 4000)} configurations for the coupling figures)."]
    return "\n".join(out)


def rq2(root: Path) -> str:
    d = _load(root, "docs/rq2_coupling.json")
    a = d["arms"]["3"]
    b, cs, pj, cor = a["blocks"], a["coupling_stats"], a["per_dof_mean_coupling"], a["coriolis"]
    P = d["paper"]

    def blk(x):
        return f"{x['min']:.3f} / {x['median']:.3f} / {x['max']:.3f}"
    st, fl = cor["single_target_ramp"], cor["five_leg_fastest_leg"]
    rows = [
        ["bellows-bellows median (diagonal counted)", f"{P['bellows_bellows_median']:.3f}",
         f"{cs['coupling_bellows_bellows_median']:.3f}"],
        ["bellows-bellows off-diagonal min / median / max",
         f"{P['bellows_bellows_min']:.3f} / - / -", blk(b["bellows_bellows"])],
        ["joint-joint median (diagonal counted)", f"{P['joint_joint_median']:.3f}",
         f"{cs['coupling_joint_joint_median']:.3f}"],
        ["joint-joint off-diagonal min / median / max", "-", blk(b["joint_joint"])],
        ["cross-class median (off-diagonal min / median / max)",
         f"{P['cross_class_median']:.3f}", blk(b["cross_class"])],
        ["per-joint mean, yaw", f"{P['yaw_joint_mean']:.3f}", f"{a['yaw_joint_mean']:.3f}"],
        ["per-joint mean, pitch", f"{P['pitch_joint_mean']:.3f}", f"{a['pitch_joint_mean']:.3f}"],
        ["per-bellows mean (L1, L2, L3)", "-",
         ", ".join(f"{pj[k]['mean']:.3f}" for k in ("L1", "L2", "L3"))],
        ["Coriolis share, single-target ramp (median over configurations, worst DOF)",
         f"{P['coriolis_share_pct']:.3f} %",
         f"{st['worst_dof_median_pct']:.3f} % (95th pct {st['worst_dof_p95_pct']:.3f} %)"],
        ["Coriolis share, five-leg fastest leg", "-",
         f"{fl['worst_dof_median_pct']:.2f} % (max {fl['worst_dof_max_pct']:.2f} %)"],
        ["speed multiple of the single-target ramp for a 1 % / 10 % share", "-",
         f"{st['speed_multiple_for_1pct']:.1f}x / {st['speed_multiple_for_10pct']:.0f}x"],
    ]
    out = _table(["figure (N = 3)", "paper", "ours"], rows)
    out += ["", f"r_ij = |M_ij| / sqrt(M_ii M_jj) of M(q) (eq. 5) over {d['configs']:,} "
            f"collision-free configurations (seed {d['seed']}); from `docs/rq2_coupling.json` "
            f"(`{d['command']}`; {d.get('machine', '')}, {d['wall_s']:.0f} s)."]
    return "\n".join(out)


NARROW_STAGES = (
    ("BC [256, 256]", "docs/run_summaries/n3_narrow_256_table.json", "bc", 17.7),
    ("DAgger round 1 [256, 256]", "docs/run_summaries/n3_narrow_256_table.json", "dagger_1", None),
    ("DAgger round 2 [256, 256]", "docs/run_summaries/n3_narrow_256_table.json", "dagger_2", 64.1),
    ("[1024, 1024], the round-2 aggregate refitted", "docs/run_summaries/n3_narrow_1024_wh0.json",
     None, 78.8),
    ("+ w_h = 6", "docs/run_summaries/n3_narrow_1024.json", None, "student_n3_narrow"),
)


def narrow_stages(root: Path) -> str:
    rows = []
    for label, src, key, paper in NARROW_STAGES:
        d = _load(root, src)
        if key is not None:
            r = d["rows"][key]
            per = [p["success"]["rate"] for p in r["per_seed"]]
            ks = sum(p["success"]["k"] for p in r["per_seed"])
            n = sum(p["success"]["n"] for p in r["per_seed"])
            coll = sum(p["collision"]["k"] for p in r["per_seed"])
            pool = _rate(ks, n)
        else:
            per, pool, coll, n, _, _ = _eval_pool(d["evaluation"])
        pv = _paper(root, paper) if isinstance(paper, str) else paper
        rows.append([label, " / ".join(_pct(x) for x in per), f"{_pct(pool['rate'])} {_ci(pool)}",
                     f"{coll} of {n}", "-" if pv is None else f"{pv:.1f} %", f"`{src}`"])
    out = _table(["stage", "seeds 1000 / 2000", "pooled (95 % CI)", "collisions", "paper",
                  "source"], rows)
    out += ["", "400 teacher demonstrations (relabelled closed-loop), two DAgger rounds of 300 "
            "episodes labelling every second state, 20 epochs, 200 goals per seed."]
    return "\n".join(out)


def history_students(root: Path) -> str:
    out = []
    for n in (2, 3):
        rel = f"docs/history_student_n{n}.json"
        d = _load(root, rel)
        conds = list(dict.fromkeys(c for r in d["rows"].values() for c in r))
        rows = []
        for name, r in d["rows"].items():
            cells = []
            for c in conds:
                x = r.get(c)
                cells.append("-" if x is None else f"{_pct(x['success'])}"
                             + (f" ({_pct(x['collision'])} coll.)" if x.get("collision") else ""))
            rows.append([name, *cells])
        out += [f"N = {n} ({d['episodes_per_seed']} goals per seed, seeds "
                f"{', '.join(map(str, d['seeds']))} pooled; `{rel}`):", ""]
        out += _table(["policy", *conds], rows) + [""]
    return "\n".join(out).rstrip()


RL_OFFLINE = (("SAC fine-tuning of the cloned student (stream loop, critic warm-up)",
               "docs/run_summaries/n2_sac_finetune_stream2M.json"),
              ("TD3+BC, alpha 2.5", "docs/run_summaries/n2_td3bc_50k_alpha2.5.json"),
              ("TD3+BC, alpha 0.25", "docs/run_summaries/n2_td3bc_50k_alpha0.25.json"),
              ("the cloned student (BC, the same data)", "docs/run_summaries/n2_bc_paper_1thread.json"))


def rl_offline(root: Path) -> str:
    rows = []
    for label, src in RL_OFFLINE:
        s = _load(root, src)
        _, pool, coll, n, _, _ = _eval_pool(s["evaluation"])
        tr = s.get("training", {})
        budget = (f"{tr['frames'] / 1e6:.1f}M frames, {tr.get('updates', 0):,} updates"
                  if tr.get("frames") else f"{s['updates']:,} updates" if s.get("updates")
                  else "-")
        rows.append([label, budget, f"{_pct(pool['rate'])} {_ci(pool)}", f"{coll} of {n}",
                     _minsec(s.get("wall_seconds") or s.get("train_seconds")), f"`{src}`"])
    out = _table(["run (N = 2)", "budget", "settled (2 x 500)", "collisions", "wall time",
                  "summary"], rows)
    out += ["", "The paper: SAC fine-tuning falls to 14-15 %; TD3+BC is its open \"proper test\"."]
    return "\n".join(out)


def fast_latency(root: Path) -> str:
    """The plain students' cost per decision, ONNX Runtime against FastPolicy's one compiled
    call, from ``bench_policy.py``'s JSON (issue 22's latency goals)."""
    rows = []
    cpus = set()
    srcs = [s for s in FAST_BENCH if (Path(root) / s).is_file()]
    for src in srcs:
        d = _load(root, src)
        cpus.add(_cpu(d.get("cpu")))
        for r in d["bench_policy"]:
            for f, v in r["files"].items():
                if v.get("variant") or not f.endswith(".onnx"):
                    continue
                fast = v.get("fast")
                rows.append([f"`{f}`", str(v["widths"]), f"{v['median_us']:.1f}",
                             f"{fast['median_us']:.1f} / {fast['p95_us']:.1f}" if fast else "-",
                             f"{v.get('fast_max_action_diff', float('nan')):.1e}" if fast else "-",
                             f"{r['target_us']:g}",
                             ("**met**" if v["best_us"] <= r["target_us"] else "not met")
                             + f" ({v['best_way']})", f"`{src}`"])
                short = Path(f).stem.replace("_student", "")
                closed = [Path(root) / f"docs/run_summaries/fast_{short}_seed{sd}.json"
                          for sd in (1000, 2000)]
                run = Path(root) / "models" / f"{Path(f).stem}.run.json"
                if all(c.is_file() for c in closed) and run.is_file():
                    fast_k = [_load(root, str(c.relative_to(root)))["success"] for c in closed]
                    ev = _load(root, str(run.relative_to(root)))["evaluation"]
                    file_k = [ev[f"student_seed{sd}"]["success"] for sd in (1000, 2000)]
                    rows[-1].append(", ".join(f"{a['k']}/{a['n']}" for a in fast_k)
                                    + " (ONNX file: "
                                    + ", ".join(f"{b['k']}/{b['n']}" for b in file_k) + ")")
                else:
                    rows[-1].append("-")
    out = _table(["file", "network", "ONNX Runtime, bound call (us)",
                  "FastPolicy median / p95 (us)", "max action diff", "goal (us)",
                  "goal, fastest way", "source", "FastPolicy settled, seeds 1000, 2000"], rows)
    out += ["", f"`python scripts/bench_policy.py policy=FILE`, one thread, batch 1, interleaved "
            f"rounds; run on {', '.join(sorted(cpus)) or '-'}.  Settled: `scripts/evaluate.py "
            "policy=FILE fast=true episodes=500 seed=S` (`docs/run_summaries/fast_*.json`) beside "
            "the ONNX file's own score on the same goals (`models/*.run.json`)."]
    return "\n".join(out)


FAST_BENCH = ("docs/bench_fast_n2.json", "docs/bench_fast_n3.json")

# ---------------------------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------------------------
BLOCKS = {
    "headline": headline,
    "students": students,
    "make_run": make_run,
    "pipelines": pipelines,
    "plant_speed": plant_speed,
    "mpc_latency": mpc_latency,
    "teacher_n3": teacher_n3,
    "teacher_n2_conditions": _robust_block("docs/teacher_n2_conditions.json", teacher_bar_table),
    "hold_test": _table_md("docs/hold_test_n3.json",
                           " (`scripts/experiments/hold_test.py arm=n3 per_bin=3`)"),
    "hold_test_dampL0": _table_md("docs/hold_test_n3_dampL0.json",
                                  " (the same with `damp_L=0`)"),
    "robustness_n2": _table_md("docs/robustness_n2.json",
                               " (`scripts/experiments/robustness.py`, the plain students)"),
    "robustness_n3": _table_md("docs/robustness_n3.json",
                               " (`scripts/experiments/robustness.py`, the plain students)"),
    "robust_students_n2": _robust_block("docs/robust_students_n2.json"),
    "robust_students_n3": _robust_block("docs/robust_students_n3.json"),
    "robust_students_teacher_n3": _robust_block("docs/robust_students_teacher_n3.json"),
    "robust_students_n2_observer_only": _robust_block("docs/robust_students_n2_observer_only.json"),
    "robust_latency": lambda root: robust_latency_table(
        [f"docs/bench_robust_n{n}.json" for n in (2, 3)]),
    "int8_avx2_n3": _robust_block("docs/int8_avx2_n3.json"),
    "depth_ladder_n3_narrow": _table_md("docs/depth_ladder_n3_narrow.json",
                                        " (`scripts/experiments/depth_ladder.py`)"),
    "rq6": rq6,
    "fast_latency": fast_latency,
    "pipeline_bound": pipeline_bound,
    "calibration": calibration,
    "rq2": rq2,
    "narrow_stages": narrow_stages,
    "history_students": history_students,
    "rl_offline": rl_offline,
    "latency": latency,
    "quantized": quantized,
}


def render_text(root: Path, text: str) -> str:
    """``text`` with every ``report:NAME`` block replaced by ``BLOCKS[NAME](root)``; an unknown
    name raises ``KeyError`` naming it."""
    def sub(m):
        name = m.group(1)
        if name not in BLOCKS:
            raise KeyError(f"report block {name!r}: unknown (known: {', '.join(sorted(BLOCKS))})")
        return f"<!-- report:{name} -->\n{BLOCKS[name](root)}\n<!-- /report:{name} -->"
    return MARK.sub(sub, text)


def render(root: Path) -> dict:
    """{doc path relative to ``root``: (current text, regenerated text)} for every doc of DOCS
    that exists.  Block captions name files relative to ``root``, so run from there."""
    out = {}
    for rel in DOCS:
        p = Path(root) / rel
        if p.is_file():
            cur = p.read_text()
            out[rel] = (cur, render_text(root, cur))
    return out


# ---------------------------------------------------------------------------------------------
# figures: drawn by their scripts from these sources, stamped with the sources' digest
# ---------------------------------------------------------------------------------------------
_FIG = "python scripts/experiments/figures.py"
_OVER = "overwrite=true"  # the committed figure is replaced: only when told
FIGURES = {
    "latency": (["docs/latency.json"],
                f"{_FIG} figure=latency json=docs/latency.json out=docs/figures/latency {_OVER}"),
    "hold_test": (["docs/hold_test_n3.json"],
                  f"{_FIG} figure=hold json=docs/hold_test_n3.json out=docs/figures/hold_test {_OVER}"),
    "distill_n2": (["models/n2_dagger_student.run.json"],
                   f"{_FIG} figure=distill summary=models/n2_dagger_student.run.json round_episodes=500 "
                   "paper_n2=true \"title='N = 2: the committed student'\" "
                   f"out=docs/figures/distill_n2 {_OVER}"),
    "distill_n3": (["models/n3_widened_student.run.json"],
                   f"{_FIG} figure=distill summary=models/n3_widened_student.run.json round_episodes=500 "
                   "teacher_k=1000 teacher_n=1000 \"title='N = 3 widened: the committed student'\" "
                   f"out=docs/figures/distill_n3 {_OVER}"),
    "labels_n2": (["docs/run_summaries/n2_relabel_run.json",
                   "docs/run_summaries/n2_dart_dagger_state.json",
                   "docs/run_summaries/make_run_default_dagger_state.json"],
                  f"{_FIG} figure=labels \"runs=['closed-loop demos relabelled, paper profile (before)="
                  "docs/run_summaries/n2_relabel_run.json:500','fresh-solve DART demos, paper "
                  "profile (now)=docs/run_summaries/n2_dart_dagger_state.json:500',"
                  "'fresh-solve DART demos, make run ([256,256], 1,500 demos)=docs/run_summaries/"
                  f"make_run_default_dagger_state.json:200']\" out=docs/figures/labels_n2 {_OVER}"),
    "rq6_curves": ([src for _, src, _ in RQ6],
                   f"{_FIG} figure=rq6 \"runs=[" + ",".join(f"'{lab}={src}'" for lab, src, _ in RQ6)
                   + f"]\" out=docs/figures/rq6_curves {_OVER}"),
    "robustness": (["docs/robustness_n2.json", "docs/robustness_n3.json"],
                   "python scripts/experiments/robustness.py plot_only=[docs/robustness_n2.json,"
                   "docs/robustness_n3.json] plot_stem=docs/figures/robustness " + _OVER),
    "distill_n3_narrow": (["docs/run_summaries/n3_narrow_256_table.json",
                           "docs/run_summaries/n3_narrow_1024_wh0.json",
                           "docs/run_summaries/n3_narrow_1024.json",
                           "docs/run_summaries/n3_narrow_256.json"],
                          f"{_FIG} figure=distill stages=docs/run_summaries/n3_narrow_256_table.json "
                          "\"append_summary=['[1024,1024] refit=docs/run_summaries/n3_narrow_1024_wh0.json',"
                          "'[1024,1024] + w_h 6=docs/run_summaries/n3_narrow_1024.json']\" "
                          "teacher_summary=docs/run_summaries/n3_narrow_256.json "
                          "\"title='N = 3 narrow task: the stages of the paper at a reduced scale'\" "
                          f"out=docs/figures/distill_n3_narrow {_OVER}"),
    "rollout3d_n3": (["models/n3_widened_student.onnx"],
                     f"{_FIG} figure=rollout3d policy=models/n3_widened_student.onnx seed=1000 "
                     f"out=docs/figures/rollout3d_n3 {_OVER}"),
    "robust_students": (["docs/robust_students_n2.json", "docs/robust_students_n3.json"],
                        "python scripts/experiments/robust_students.py plot=[docs/robust_students_n2.json,"
                        "docs/robust_students_n3.json] figure=docs/figures/robust_students "
                        + _OVER),
}


# drawn by the experiment that computes them (their data is more than the committed JSON holds):
# listed so that every committed figure has a known command; not redrawn by scripts/report.py
EXPERIMENT_FIGURES = {
    "rq2_coupling": "python scripts/experiments/rq2_coupling.py closed_loop=true overwrite=true",
    "history_student_n2": "python scripts/experiments/history_student.py arm=n2 ... plot=true "
                          "overwrite=true (docs/results.md section 5)",
    "history_student_n3": "python scripts/experiments/history_student.py arm=n3 ... plot=true "
                          "overwrite=true",
    "rollout_n3": "python scripts/rollout_demo.py policy=models/n3_widened_student.onnx "
                  "out=docs/figures/rollout_n3.gif overwrite=true",
}


def sources_digest(root: Path, sources: list) -> str:
    """SHA-256 over the named files' bytes, in order (the stamp a figure carries)."""
    h = hashlib.sha256()
    for rel in sources:
        h.update(rel.encode() + b"\0" + (Path(root) / rel).read_bytes() + b"\0")
    return h.hexdigest()


def stamp_png(path: Path, digest: str, command: str):
    """Rewrite ``path`` with text chunks ``hybridrl-sources`` (the digest) and
    ``hybridrl-command`` (how it was drawn)."""
    from PIL import Image, PngImagePlugin

    img = Image.open(path)
    img.load()
    info = PngImagePlugin.PngInfo()
    for k, v in img.text.items() if hasattr(img, "text") else ():
        if not k.startswith("hybridrl-"):
            info.add_text(k, v)
    info.add_text("hybridrl-sources", digest)
    info.add_text("hybridrl-command", command)
    img.save(path, pnginfo=info)


def png_stamp(path: Path) -> str | None:
    from PIL import Image

    with Image.open(path) as img:
        img.load()
        return getattr(img, "text", {}).get("hybridrl-sources")


def stale_figures(root: Path) -> list:
    """[(stem, why)] of the registered figures whose PNG stamp is not their sources' digest."""
    bad = []
    for stem, (sources, _) in FIGURES.items():
        png = Path(root) / "docs" / "figures" / f"{stem}.png"
        if not png.is_file():
            bad.append((stem, "missing"))
            continue
        got = png_stamp(png)
        if got != sources_digest(root, sources):
            bad.append((stem, "unstamped" if got is None else "drawn from other data"))
    return bad
