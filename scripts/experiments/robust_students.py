"""Robust students (issue 21): every exported policy under every condition a real arm meets,
scored with ``scripts/evaluate.py``'s own parse / build (the same keys, the same refusals) on
the goal-reaching protocol, 500 goals per seed at the evaluation seeds.

    python scripts/experiments/robust_students.py \\
        policies=[models/n2_robust_student.onnx,models/n2_dagger_student_small.onnx] \\
        out=docs/robust_students_n2.json overwrite=true
    python scripts/experiments/robust_students.py table=docs/robust_students_n2.json

Conditions (``conditions=[...]``; each is ``+``-joined parts):
  nominal        the nominal plant
  payloadX       X kg at the end effector from the start (``payload=X``)
  payloadX@K     the same load picked up at env step K (``payload=X payload_step=K``)
  massX          every mass and inertia times X (``mass_scale=X``)
  noiseS         S times the sensor noise model on what the policy sees (``sensor_noise=S``)
e.g. ``payload0.25+mass1.4``.  Each (policy, condition, seed) is one ``evaluate.py`` run; its
command line is stored with its result, so any row can be reproduced alone.  Runs go to
``jobs`` worker processes (one thread each: default 2, both cores); the JSON is rewritten
after every run and a rerun with the same ``out`` skips what it holds (resumable; a committed
file only with ``overwrite=true``).
``table=JSON`` prints the markdown table of a saved run against the issue's goals (``GOALS``);
(the docs' copies are written by ``scripts/report.py`` from the same functions);
``plot=[JSON,...] figure=PATH`` draws them (default: beside the first JSON, so a user's own run
does not overwrite the committed figure); ``teacher_bar=JSON`` and ``latency=[JSON,...]``
print those tables.
Prints one JSON object last.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[2]
from hybridrl import report
from hybridrl.cli import run_main
from hybridrl.cli.args import (creatable, existing_file, existing_files, key, parse,
                               refuse_committed, seeds)
from hybridrl.config import ConfigError

PROG = "robust_students.py"

# payload0.25@40: a pick-up in the middle of the motion (beyond the list: most episodes
# settle before step 100, about 80 steps in the mean, so that at step 100 meets fewer of them)
DEFAULT_CONDITIONS = ("nominal,payload0.10,payload0.25,payload0.35,mass0.8,mass1.4,mass1.6,"
                      "payload0.25+mass1.4,payload0.25@100,payload0.25@40,payload0.25+noise1")
# issue 21's "Done when": (min settled success %, collisions must be 0) per condition
GOALS = report.GOALS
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
            raise ValueError(f"policies: {policy!r}; allowed: a file or teacher:ARM:TASK "
                             "(e.g. teacher:n2:raw)")
        return ["policy=teacher", f"arm={parts[1]}", f"task={parts[2]}"]
    if not Path(policy).is_file():
        raise ValueError(f"policies: {policy!r}: no such file")
    return [f"policy={policy}"]


def applies(policy: str, condition: str) -> bool:
    """Whether ``condition`` is run for ``policy``: the teacher reads the plant state, so the
    sensor-noise conditions (noise on what a policy observes) are not its."""
    return not (policy.startswith("teacher") and "noise" in condition)


def _run(policy: str, condition: str, seed: int, episodes: int) -> dict:
    """One evaluate.py run in this worker (one thread)."""
    import torch

    from hybridrl import evaluation as ev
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
    """jobs=1: the runs one after another in this process, lazily (``submit`` returns an
    object whose ``result()`` runs it)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        return type("_Lazy", (), {"result": lambda _self: fn(*args)})()


def _key(r):
    return (r["policy"], r["condition"], int(r["seed"]))


# the tables live in hybridrl.report (scripts/report.py writes them into the docs)
pooled = report.robust_pooled
policies = report.robust_policies
_kind = report._kind
table = report.robust_table
latency_table = report.robust_latency_table
teacher_bar_table = report.teacher_bar_table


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
            step = Path(pol).stem.endswith("_step")  # the step-observer file it replaced
            ax.bar(xs, rate_, w, yerr=[lo, hi], capsize=2, label=Path(pol).stem,
                   color="C4" if step else f"C{_kind(pol)}", hatch="//" if step else None)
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


@dataclass
class Keys:
    policies: list[str] = key(default=[], allowed="a list of exported policies (files) or "
                              "teacher:ARM:TASK, e.g. [models/n2_robust_student.onnx,teacher:n2:raw]")
    conditions: list[str] = key(default=DEFAULT_CONDITIONS.split(","))
    seeds: list[int] = seeds()
    episodes: int = key(ge=1, default=500)
    jobs: int = key(ge=1, default=2)
    out: Optional[str] = key(check=creatable, null="none (needed to run)", default=None)
    table: Optional[str] = key(check=existing_file, null="no", default=None)
    latency: Optional[list[str]] = key(check=existing_files, length=(1, None), null="no",
                                       default=None)
    plot: Optional[list[str]] = key(check=existing_files, length=(1, None), null="no",
                                    default=None)
    figure: Optional[str] = key(check=creatable, null="beside the first plot JSON",
                                default=None)
    teacher_bar: Optional[str] = key(check=existing_file, null="no", default=None)
    overwrite: bool = key(default=False)


MODES = ("table", "teacher_bar", "plot", "latency")


def _check(a: dict) -> None:
    modes = [m for m in MODES if a[m] is not None]
    if len(modes) > 1:
        raise ConfigError(f"{modes[0]} and {modes[1]}: one at a time; allowed: one "
                          f"of {', '.join(MODES)}, or a run (policies, out)")
    if a["plot"] is not None:
        fig = a["figure"] or str(Path(a["plot"][0]).with_suffix(""))
        refuse_committed({**a, "figure": fig}, "figure", fig + ".png", fig + ".pdf")
    if modes:
        return
    if not a["policies"] or a["out"] is None:
        raise ConfigError(f"policies={a['policies']!r} out={a['out']!r}: a run needs both "
                          "(or table=JSON, teacher_bar=JSON, plot=[JSON,...], latency=[JSON,...])")
    refuse_committed(a, "out")
    try:
        for c in a["conditions"]:
            condition_keys(c)
        for pth in a["policies"]:
            policy_keys(pth)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    from hybridrl import evaluation as ev

    # every run's keys checked before any work (evaluate.py's refusals)
    for pth in a["policies"]:
        for c in a["conditions"]:
            if not applies(pth, c):
                continue
            try:
                ev.parse([*policy_keys(pth), f"episodes={a['episodes']}", *condition_keys(c)])
            except ConfigError as err:
                raise ConfigError(f"{pth} under {c}: {err}") from None


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    a = parse(PROG, Keys, argv, __doc__, _check)
    if a is None:
        return
    for src, make in ((a["teacher_bar"], teacher_bar_table), (a["table"], table)):
        if src is not None:  # a saved JSON's table (the docs' copy: scripts/report.py)
            data = json.loads(Path(src).read_text())
            data["path"] = str(src)
            print(make(data))
            return
    if a["plot"] is not None:
        paths = [Path(p) for p in a["plot"]]
        files = plot(paths, Path(a["figure"]) if a["figure"] else paths[0].with_suffix(""))
        print(json.dumps({"figure": files}))
        return
    if a["latency"] is not None:
        print(latency_table([Path(p) for p in a["latency"]]))
        return
    conds, policies, out = a["conditions"], a["policies"], Path(a["out"])
    from hybridrl.sysinfo import cpu_info

    data = {"runs": []}
    if out.exists():
        data = json.loads(out.read_text())
    done = {_key(r) for r in data["runs"]}
    todo = [(p, c, s) for p in policies for c in conds for s in a["seeds"]
            if (p, c, s) not in done and applies(p, c)]
    data.update(cpu=cpu_info(), episodes=a["episodes"], seeds=a["seeds"],
                command="python scripts/experiments/robust_students.py " + " ".join(argv))
    out.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t0 = time.perf_counter()
    jobs = a["jobs"]
    with ProcessPoolExecutor(max_workers=jobs) if jobs > 1 else _InProcess() as pool, \
            tqdm(total=len(todo), desc="robust_students", unit="run", file=sys.stderr) as bar:
        futs = {pool.submit(_run, p, c, s, a["episodes"]): (p, c, s) for p, c, s in todo}
        for f in (as_completed(futs) if jobs > 1 else futs):
            r = f.result()
            data["runs"].append(r)
            data["runs"].sort(key=lambda r: (policies.index(r["policy"])
                                             if r["policy"] in policies else 99,
                                             conds.index(r["condition"])
                                             if r["condition"] in conds else 99, r["seed"]))
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps(data, indent=1, default=float))
            tmp.replace(out)
            bar.set_postfix_str(f"{Path(r['policy']).stem} {r['condition']} {r['seed']}: "
                                f"{100 * r['success']['rate']:.1f} %")
            bar.update()
    data["wall_s"] = time.perf_counter() - t0
    data["path"] = str(out)
    print(table(data), file=sys.stderr)
    print(json.dumps({"out": str(out), "runs": len(data["runs"]), "wall_s": data["wall_s"]}))


if __name__ == "__main__":
    run_main(main)
