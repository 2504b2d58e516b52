"""RQ4: hysteresis compensation against the crease's elastic fraction alpha, N = 3.

For alpha in {0.985, 0.95, 0.90, 0.85, 0.80} (plant *and* controller model: the sweep changes
the arm, not a mismatch), the controller runs the single-target benchmark naive (feedforward
with z = 0) and compensated (adds (1 - alpha) K_phi z dphi/dL / A to the pressure feedforward,
``hybridrl.teachers.feedforward``).  Controllers: LQR, and the MPC when available.  Tracking
error: the mean RMS bellows error (mm; hysteresis acts on the bellows) and the worst joint's RMS
error; growth is relative to alpha = 0.985.  Paper: +61 % naive, +7.5 % compensated.
Writes section "rq4" of ``out`` (the committed docs/results_tracking.md only with
``overwrite=true``) and prints one JSON object last.

    python scripts/experiments/rq4_hysteresis.py overwrite=true
    python scripts/experiments/rq4_hysteresis.py quick=true mpc=false out=/tmp/rq4.md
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
from hybridrl.teachers.perturb import perturbed
from hybridrl.teachers.references import reference

ALPHAS = (0.985, 0.95, 0.90, 0.85, 0.80)


@dataclass
class Keys(TrackingKeys):
    benchmark: str = key(choices=("single_target", "five_leg"), default="single_target")
    mpc: bool = key(default=True)  # false: skip the MPC even if it is available


def main(argv=None):
    cfg = parse("rq4_hysteresis.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg)
    torch.set_num_threads(1)
    p0 = presets(3)
    alphas = (0.985, 0.80) if a.quick else ALPHAS
    steps = 15 if a.quick else None
    names = ["lqr"] + (["mpc"] if mpc_available() and a.mpc and not a.quick else [])
    T = steps or reference(p0, a.benchmark).shape[0]
    res = {}
    t0 = time.perf_counter()
    with tqdm(total=len(names) * len(alphas) * 2 * T, desc="rq4", unit="step") as bar:
        for nm in names:
            for al in alphas:
                p = perturbed(p0, "alpha", al)
                for comp in (False, True):
                    r = run_benchmark(make_benchmark_controller(nm, p, hysteresis_comp=comp), p, a.benchmark,
                                      steps, lambda: bar.update(1))
                    r["mean_L_mm"] = sum(r["rms_L_mm"]) / len(r["rms_L_mm"])
                    res[f"{nm}|{al}|{comp}"] = r
    wall = time.perf_counter() - t0
    cmd = "python scripts/experiments/rq4_hysteresis.py" + (" quick=true" if a.quick else "")
    lines = ["## RQ4: hysteresis compensation against alpha", "",
             f"Command: `{cmd}` (wall {wall:.0f} s), benchmark {a.benchmark}.  alpha set in plant "
             "and model.  Growth is relative to alpha = 0.985; paper: +61 % naive, +7.5 % "
             "compensated.", "",
             "| Controller | alpha | naive bellows RMS (mm) | growth | comp. bellows RMS (mm) | growth | naive worst joint (rad) | growth | comp. worst joint (rad) | growth |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    growth = {}
    for nm in names:
        b0 = {c: res[f"{nm}|{alphas[0]}|{c}"] for c in (False, True)}
        for al in alphas:
            row = [CONTROLLER_LABELS[nm], f"{al:.3f}"]
            for c in (False, True):
                r = res[f"{nm}|{al}|{c}"]
                gL = 100 * (r["mean_L_mm"] / b0[c]["mean_L_mm"] - 1)
                row += [f"{r['mean_L_mm']:.4f}", f"{gL:+.1f} %"]
            for c in (False, True):
                r = res[f"{nm}|{al}|{c}"]
                gT = 100 * (r["worst_theta"] / b0[c]["worst_theta"] - 1)
                row += [f"{r['worst_theta']:.4f}", f"{gT:+.1f} %"]
            lines.append("| " + " | ".join(row) + " |")
        for c in (False, True):
            last = res[f"{nm}|{alphas[-1]}|{c}"]
            growth[f"{nm}|{'comp' if c else 'naive'}"] = {
                "bellows_pct": 100 * (last["mean_L_mm"] / b0[c]["mean_L_mm"] - 1),
                "worst_joint_pct": 100 * (last["worst_theta"] / b0[c]["worst_theta"] - 1)}
    write_markdown_section(a.out, "rq4", "\n".join(lines), title="Tracking results (issue 3)")
    out = {"experiment": "rq4_hysteresis", "quick": a.quick, "alphas": list(alphas),
           "controllers": names, "growth": growth, "wall_s": round(wall, 1), "results": res,
           "out": a.out}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    run_main(main)
