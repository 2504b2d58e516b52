"""RQ1: the three inner pressure loops under the identical outer controller, N = 3.

The outer controller is the two-timescale MPC when ``hybridrl.teachers.mpc`` imports, else the
LQR (noted in the table).  Inner loops (``hybridrl.teachers.pressure``): modeled
(feedback-linearizing, lambda_P = 50 1/s), naive PI, ideal (P := P_cmd at every step).
Single-target benchmark (and the five-leg one unless ``quick=true``), nominal plant: RMS bellows
error (mm) and RMS pressure error P - P_cmd (kPa, after each step), per bellows and averaged.
Writes section "rq1" of ``out`` (the committed docs/results_tracking.md only with
``overwrite=true``) and prints one JSON object last.

    python scripts/experiments/rq1_pressure_loop.py overwrite=true
    python scripts/experiments/rq1_pressure_loop.py quick=true out=/tmp/rq1.md
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from types import SimpleNamespace

import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import TrackingKeys, key, parse, refuse_committed
from hybridrl.plant import presets
from hybridrl.files import write_markdown_section
from hybridrl.teachers.benchmarks import (CONTROLLER_LABELS, make_benchmark_controller,
                                          mpc_available, run_benchmark)
from hybridrl.teachers.references import reference

LOOPS = ("modeled", "naive_pi", "ideal")
LABELS = {"modeled": "modeled (feedback-linearizing)", "naive_pi": "naive PI", "ideal": "ideal"}


@dataclass
class Keys(TrackingKeys):
    # outer controller (auto: MPC when available, else LQR)
    outer: str = key(choices=("auto", "mpc", "lqr"), default="auto")


def main(argv=None):
    cfg = parse("rq1_pressure_loop.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg)
    torch.set_num_threads(1)
    p = presets(3)
    outer = a.outer if a.outer != "auto" else ("mpc" if mpc_available() else "lqr")
    steps = 15 if a.quick else None
    benches = ["single_target"] if a.quick else ["single_target", "five_leg"]
    total = sum(len(LOOPS) * (steps or reference(p, b).shape[0]) for b in benches)
    res = {}
    t0 = time.perf_counter()
    with tqdm(total=total, desc="rq1", unit="step") as bar:
        for b in benches:
            for loop in LOOPS:
                ctrl = make_benchmark_controller(outer, p, pressure_loop=loop)
                res[f"{b}|{loop}"] = run_benchmark(ctrl, p, b, steps, lambda: bar.update(1))
    wall = time.perf_counter() - t0
    cmd = "python scripts/experiments/rq1_pressure_loop.py" + (" quick=true" if a.quick else "")
    lines = ["## RQ1: inner pressure loop under the identical outer controller", "",
             f"Command: `{cmd}` (wall {wall:.0f} s).  Outer controller: {CONTROLLER_LABELS[outer]}"
             + ("" if outer == "mpc" else " (the MPC was not available; LQR used instead)")
             + ".  Paper (single target): bellows RMS error within 2.4 % across the three loops, "
             "pressure error differing 2x.", ""]
    for b in benches:
        base = res[f"{b}|modeled"]
        bm = sum(base["rms_L_mm"]) / len(base["rms_L_mm"])
        lines += [f"### {b}", "",
                  "| inner loop | bellows RMS (mm) L1/L2/L3 | mean | vs modeled | pressure RMS err (kPa) P1/P2/P3 | mean | worst joint (rad) |",
                  "|---|---|---|---|---|---|---|"]
        for loop in LOOPS:
            r = res[f"{b}|{loop}"]
            mL = sum(r["rms_L_mm"]) / len(r["rms_L_mm"])
            mP = sum(r["rms_P_err_kPa"]) / len(r["rms_P_err_kPa"])
            r["mean_L_mm"], r["mean_P_err_kPa"] = mL, mP
            lines.append(f"| {LABELS[loop]} | " + "/".join(f"{v:.3f}" for v in r["rms_L_mm"])
                         + f" | {mL:.3f} | {100 * (mL / bm - 1):+.1f} % | "
                         + "/".join(f"{v:.3f}" for v in r["rms_P_err_kPa"])
                         + f" | {mP:.3f} | {r['worst_theta']:.4f} |")
        lines.append("")
    write_markdown_section(a.out, "rq1", "\n".join(lines), title="Tracking results (issue 3)")
    out = {"experiment": "rq1_pressure_loop", "quick": a.quick, "outer": outer,
           "wall_s": round(wall, 1), "results": res, "out": a.out}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    run_main(main)
