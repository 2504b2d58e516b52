"""RQ3: tracking of PID, LQR, LQR (decoupled gain) and MPC on the two benchmarks at N = 3.

Tables (markdown, to ``out``, section "rq3"):
  1. single-target benchmark, nominal plant, no estimator: per-joint RMS error, worst joint's
     RMS torque, RMS bellows error, colliding steps (the paper's Table "Tracking");
  2. the same on the five-leg benchmark;
  3. end-effector payload 0.10 and 0.25 kg (plant only), estimator off/on, single target;
  4. +40 % mass and inertia (plant only), single target.
The MPC is included when ``hybridrl.teachers.mpc`` imports; otherwise its rows are skipped with
a note.  ``tune_pid=true`` re-runs the PID gain search (``hybridrl.teachers.pid.tune_pid``) first
and uses its gains.  Prints one JSON object last.

    python scripts/experiments/rq3_tracking.py overwrite=true  # full size, ~10 min on 1 core
    python scripts/experiments/rq3_tracking.py quick=true mpc=false out=/tmp/rq3.md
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
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.teachers import pid as pid_mod
from hybridrl.files import write_markdown_section
from hybridrl.teachers.benchmarks import (CONTROLLER_LABELS, make_benchmark_controller,
                                          mpc_available, run_benchmark)
from hybridrl.teachers.closedloop import run_closed_loop, tracking_metrics
from hybridrl.teachers.perturb import perturbed
from hybridrl.teachers.references import home, reference

PAPER_SINGLE = {"pid": ([0.073, 0.013, 0.064], 4.83), "lqr": ([0.020, 0.029, 0.017], 1.32),
                "lqr_decoupled": ([0.023, 0.021, 0.017], 1.32), "mpc": ([0.031, 0.025, 0.014], 1.32)}
PAPER_FIVE = {"pid": (0.076, 4.81), "lqr": (0.044, 1.24), "lqr_decoupled": (0.044, None),
              "mpc": (0.060, 1.27)}
PAPER_MASS = {"pid": 0.066, "lqr": 0.031, "mpc": 0.062}
PAPER_PAYLOAD = {("lqr", False): 0.062, ("lqr", True): 0.009, ("mpc", False): 0.077,
                 ("mpc", True): 0.001, ("pid", False): 0.049}  # PID: its worst joint

TUNE_STAGES = [
    ("joint", {"kp_th": [1, 3, 10, 30], "kd_th": [0.003, 0.01, 0.03, 0.1], "ki_th": [1, 5, 20, 60]}),
    ("bellows", {"kp_L": [3e5, 1e6, 3e6], "ki_L": [1e7, 3e7, 1e8], "kd_L": [1e3, 3e3, 1e4]}),
    ("joint", {"kp_th": [1, 3, 10, 30], "kd_th": [0.003, 0.01, 0.03, 0.1], "ki_th": [1, 5, 20, 60]}),
]


def tune(p, steps, bar):
    """The documented PID tuning procedure: tune_pid on the single-target benchmark, nominal."""
    q_d = reference(p, "single_target")
    x0, _ = equilibrium_state(p, home(p).unsqueeze(0))
    T = min(steps, q_d.shape[0])

    def rollout(ctrl, B):
        out = run_closed_loop(ctrl, p, x0.expand(B, -1), q_d, T, progress=lambda: bar.update(1))
        m = tracking_metrics(p, out)
        return m["rms_theta"], m["rms_L"]
    return pid_mod.tune_pid(p, rollout, TUNE_STAGES)


def fmt(v, d=3):
    return "—" if v is None else f"{v:.{d}f}"


@dataclass
class Keys(TrackingKeys):
    tune_pid: bool = key(default=False)  # re-run the PID gain search first
    mpc: bool = key(default=True)  # false: skip the MPC even if it is available


def main(argv=None):
    cfg = parse("rq3_tracking.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg)
    torch.set_num_threads(1)
    p = presets(3)
    steps = 15 if a.quick else None
    names = ["pid", "lqr", "lqr_decoupled"]
    have_mpc = mpc_available() and a.mpc
    if have_mpc:
        names.append("mpc")
    T1 = reference(p, "single_target").shape[0] if steps is None else steps
    T5 = reference(p, "five_leg").shape[0] if steps is None else steps
    payloads = [0.25] if a.quick else [0.10, 0.25]
    total = len(names) * (2 * T1 + T5 + 2 * len(payloads) * T1)
    tuned = None
    t_start = time.perf_counter()
    with tqdm(total=total, desc="rq3", unit="step") as bar:
        if a.tune_pid:
            bar.total += (len(TUNE_STAGES) + 1) * T1  # one batched rollout per stage + confirm
            tuned, records = tune(p, T1, bar)
            pid_mod.PID_GAINS.update(tuned)
        prog = lambda: bar.update(1)  # noqa: E731
        res = {"single_target": {}, "five_leg": {}, "payload": {}, "mass_1.4": {}}
        for nm in names:
            for bench in ("single_target", "five_leg"):
                res[bench][nm] = run_benchmark(make_benchmark_controller(nm, p), p, bench, steps, prog)
            p_mass = perturbed(p, "mass_scale", 1.4)
            res["mass_1.4"][nm] = run_benchmark(make_benchmark_controller(nm, p), p_mass, "single_target",
                                                steps, prog)
            for m in payloads:
                for est in (False, True):
                    r = run_benchmark(make_benchmark_controller(nm, p, estimator=est),
                                      perturbed(p, "payload", m), "single_target", steps, prog)
                    res["payload"][f"{nm}|{m}|{est}"] = r
    wall = time.perf_counter() - t_start

    lines = ["## RQ3: tracking at N = 3", ""]
    cmd = "python scripts/experiments/rq3_tracking.py" + (" quick=true" if a.quick else "")
    lines += [f"Command: `{cmd}` (wall {wall:.0f} s).  Ours / paper; RMS over every 5 ms step of "
              "the benchmark; torque is the worst joint's RMS applied torque; colliding steps from "
              "`collision_report`." + ("" if have_mpc else "  MPC not available: rows skipped."), ""]
    lines += ["### Single-target benchmark (nominal plant, no estimator)", "",
              "| Controller | θ1 (rad) | θ2 (rad) | θ3 (rad) | RMS τ (N m) | bellows RMS (mm) | coll. steps | paper θ1/θ2/θ3, τ |",
              "|---|---|---|---|---|---|---|---|"]
    for nm in names:
        r = res["single_target"][nm]
        pth, ptau = PAPER_SINGLE[nm]
        lines.append(f"| {CONTROLLER_LABELS[nm]} | " + " | ".join(fmt(v) for v in r["rms_theta"])
                     + f" | {r['rms_tau_worst']:.2f} | " + "/".join(f"{v:.2f}" for v in r["rms_L_mm"])
                     + f" | {r['colliding_steps']} | " + "/".join(f"{v:.3f}" for v in pth)
                     + f", {ptau:.2f} |")
    lines += ["", "### Five-leg benchmark (nominal plant, no estimator)", "",
              "| Controller | θ1 (rad) | θ2 (rad) | θ3 (rad) | worst (rad) | RMS τ (N m) | coll. steps | paper worst, τ |",
              "|---|---|---|---|---|---|---|---|"]
    for nm in names:
        r = res["five_leg"][nm]
        pw, pt = PAPER_FIVE[nm]
        lines.append(f"| {CONTROLLER_LABELS[nm]} | " + " | ".join(fmt(v) for v in r["rms_theta"])
                     + f" | {r['worst_theta']:.3f} | {r['rms_tau_worst']:.2f} | {r['colliding_steps']}"
                     f" | {fmt(pw)}, {fmt(pt, 2)} |")
    lines += ["", "### Payload at the end effector (plant only), single target", "",
              "RMS over the whole benchmark, and the final error (mean |θ - θ_d| over the last 0.5 s "
              "of the hold; the paper's payload figures are final errors on the loaded pitch joint).", "",
              "| Controller | payload (kg) | estimator | RMS θ1 | RMS θ2 (pitch) | RMS θ3 | worst RMS (rad) | final θ1/θ2/θ3 (rad) | final worst | RMS τ | paper final pitch |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for nm in names:
        for m in payloads:
            for est in (False, True):
                r = res["payload"][f"{nm}|{m}|{est}"]
                pp = PAPER_PAYLOAD.get((nm, est)) if m == 0.25 else None
                lines.append(f"| {CONTROLLER_LABELS[nm]} | {m:.2f} | {'on' if est else 'off'} | "
                             + " | ".join(fmt(v) for v in r["rms_theta"])
                             + f" | {r['worst_theta']:.3f} | " + "/".join(f"{v:.3f}" for v in r["final_theta"])
                             + f" | {max(r['final_theta']):.3f} | {r['rms_tau_worst']:.2f} | {fmt(pp)} |")
    lines += ["", "### +40 % mass and inertia (plant only), single target, no estimator", "",
              "| Controller | θ1 | θ2 | θ3 | worst (rad) | RMS τ | paper worst |", "|---|---|---|---|---|---|---|"]
    for nm in names:
        r = res["mass_1.4"][nm]
        lines.append(f"| {CONTROLLER_LABELS[nm]} | " + " | ".join(fmt(v) for v in r["rms_theta"])
                     + f" | {r['worst_theta']:.3f} | {r['rms_tau_worst']:.2f} | {fmt(PAPER_MASS.get(nm))} |")
    if tuned is not None:
        lines += ["", f"PID gains from `tune_pid=true`: `{json.dumps(tuned)}`"]
    write_markdown_section(a.out, "rq3", "\n".join(lines), title="Tracking results (issue 3)")
    summary = {"experiment": "rq3_tracking", "quick": a.quick, "mpc": have_mpc, "wall_s": round(wall, 1),
               "pid_gains": {k: list(v) if isinstance(v, (list, tuple)) else v
                             for k, v in pid_mod.PID_GAINS.items()},
               "results": res, "out": a.out}
    if tuned is not None:
        summary["pid_tuning"] = records
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
