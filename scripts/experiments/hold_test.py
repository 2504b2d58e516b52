"""The hold test (paper, Table "Hold test"): MPC regulating at a goal's exact static equilibrium.

For goals binned by holding pressure (30, 50, 70 kPa; ``--per-bin`` goals each, the paper uses
3), the arm starts at rest at the goal posture's static equilibrium (``equilibrium_state``) and
the MPC regulates for 500 steps; *held* means the end effector never leaves 10 mm of the goal.
Second column: the ring after a 1 mm bellows kick without the outer QP (feedforward torques and
the holding pressures as P_cmd through the inner loop; the kicked bellows is the one with the
highest holding pressure): the peak end-effector excursion over 500 steps.

The pressure bound of the controller (and of the action map) is raised to ``--p-max-kpa``
(default 100 kPa) so that postures holding at 70 kPa are admissible, as in the paper.

    python scripts/experiments/hold_test.py --n 3 --per-bin 3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.plant import collision_report, forward_kinematics, mass_matrix, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow
from hybridrl.plant.linearize import equilibrium_state, holding_inputs
from hybridrl.teachers.ik import feasibility_box
from hybridrl.teachers.mpc import TwoTimescaleMPC

BINS_KPA = (30.0, 50.0, 70.0)


def pick_goals(p, per_bin: int, seed: int, width_kpa: float = 3.0, draws: int = 20000):
    """Collision-free postures in the IK box whose peak holding pressure lies within
    +-width_kpa of each bin (torques within tau_max, pressures >= 0): {bin: q [k, 2N]}."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = feasibility_box(p)
    q = lo + (hi - lo) * torch.rand(draws, p.nq, generator=g, dtype=torch.float64)
    adj, non = collision_report(p, q)
    tau0, P0 = holding_inputs(p, q)
    ok = ~(adj | non) & (tau0.abs() <= p.tau_max).all(-1) & (P0 >= 0).all(-1)
    Pm = P0.max(-1).values / 1e3
    out = {}
    for b in BINS_KPA:
        idx = torch.nonzero(ok & ((Pm - b).abs() < width_kpa)).flatten()[:per_bin]
        if len(idx) < per_bin:
            raise RuntimeError(f"only {len(idx)} postures near {b} kPa in {draws} draws")
        out[b] = q[idx]
    return out


def hold(p, q, steps: int, tol: float):
    """MPC regulation from the equilibrium at q [k, 2N] -> (held [k], peak excursion mm [k])."""
    x, _ = equilibrium_state(p, q)
    goal = forward_kinematics(p, q)
    mpc = TwoTimescaleMPC(p)
    mpc.reset(q.shape[0])
    peak = torch.zeros(q.shape[0], dtype=torch.float64)
    for _ in range(steps):
        x = step(p, x, mpc.act(x, q))
        d = (forward_kinematics(p, x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)) - goal).norm(dim=-1)
        peak = torch.maximum(peak, d)
    return peak < tol, 1e3 * peak, mpc.n_failures


def ring(p, q, steps: int, kick: float = 1e-3, omega: float = 20.0, zeta: float = 1.0):
    """Peak end-effector excursion (mm) after a 1 mm kick of the highest-pressure bellows,
    outer QP removed: P_cmd = the holding pressures through the inner loop only.  The joints
    keep the feedforward torque plus a joint PD scaled by the joint's own inertia M_ii (natural
    frequency ``omega`` rad/s, damping ratio ``zeta``): with the feedforward alone an upright
    pitch joint is an inverted pendulum and falls, which is not the bellows ring measured here."""
    Mii = torch.diagonal(mass_matrix(p, q), dim1=-2, dim2=-1)[..., 0::2]
    kp, kd = omega**2 * Mii, 2 * zeta * omega * Mii
    x, _ = equilibrium_state(p, q)
    tau0, P0 = holding_inputs(p, q)
    goal = forward_kinematics(p, q)
    k = P0.argmax(-1)
    s = x.unflatten(-1, (p.n, 6)).clone()
    rows = torch.arange(q.shape[0])
    L = s[rows, k, 2]
    s[rows, k, 2] = torch.where(L + kick <= p.L_max, L + kick, L - kick)  # kick into the box
    x = s.flatten(-2)
    peak = torch.zeros(q.shape[0], dtype=torch.float64)
    for _ in range(steps):
        s = x.unflatten(-1, (p.n, 6))
        mdot = feedback_linearizing_flow(p, s[..., 2], s[..., 3], s[..., 4], P0)
        tau = tau0 - kp * (s[..., 0] - q[..., 0::2]) - kd * s[..., 1]
        x = step(p, x, torch.stack([tau, mdot], -1).flatten(-2))
        d = (forward_kinematics(p, x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)) - goal).norm(dim=-1)
        peak = torch.maximum(peak, d)
    return 1e3 * peak


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--per-bin", type=int, default=3)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--p-max-kpa", type=float, default=100.0)
    ap.add_argument("--table", type=str, default=None, help="write the markdown table here")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    p = presets(a.n, P_max=a.p_max_kpa * 1e3)
    goals = pick_goals(p, a.per_bin, a.seed)
    rows = []
    for b in tqdm(BINS_KPA, desc="hold test", file=sys.stderr):
        q = goals[b]
        held, peak, fails = hold(p, q, a.steps, 0.010)
        rg = ring(p, q, a.steps)
        rows.append({"bin_kpa": b, "held": int(held.sum()), "goals": int(q.shape[0]),
                     "peak_excursion_mm": [round(float(v), 2) for v in peak],
                     "ring_after_1mm_kick_mm": [round(float(v), 2) for v in rg],
                     "qp_failures": int(fails)})
    lines = ["| Holding pressure | Held (paper) | Held (ours) | Peak excursion (mm) | "
             "Ring after 1 mm kick (mm), paper | ours |", "|---|---|---|---|---|---|"]
    paper = {30.0: ("3/3", "1.2-1.6"), 50.0: ("1/3", "3.8-13.2"), 70.0: ("1/3", "7.6-13.4")}
    for r in rows:
        pk, rg = r["peak_excursion_mm"], r["ring_after_1mm_kick_mm"]
        lines.append(f"| {r['bin_kpa']:.0f} kPa | {paper[r['bin_kpa']][0]} | {r['held']}/{r['goals']} | "
                     f"{min(pk):.1f}-{max(pk):.1f} | {paper[r['bin_kpa']][1]} | "
                     f"{min(rg):.1f}-{max(rg):.1f} |")
    table = "\n".join(lines)
    print(table, file=sys.stderr)
    if a.table:
        Path(a.table).write_text(table + "\n")
    out = {"n": a.n, "p_max_kpa": a.p_max_kpa, "steps": a.steps, "rows": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
