"""The hold test (paper, Table "Hold test"): MPC regulating at a goal's exact static equilibrium.

For goals binned by holding pressure (30, 50, 70 kPa; ``per_bin`` goals each, the paper uses
3), the arm starts at rest at the goal posture's static equilibrium (``equilibrium_state``) and
the MPC regulates for 500 steps; *held* means the end effector never leaves 10 mm of the goal.
Second column: the ring after a 1 mm bellows kick without the outer QP (feedforward torques and
the holding pressures as P_cmd through the inner loop; the kicked bellows is the one with the
highest holding pressure): the peak end-effector excursion over 500 steps.

Linear analysis (``linear_loops``, ``summarize_modes``; off with ``modes=false``): at each goal's
equilibrium, the bellows mode with the valves closed, the ring loop's poles (inner loop, no outer
QP) and the poles of the MPC's closed loop (its DARE gain at Ts, the inner loop at dt, lifted
over Ts): frequency and damping ratio of the least-damped modes and the spectral radius, i.e.
whether the loops the paper's limit cycle would need are unstable or marginal in this model.

The pressure bound of the controller (and of the action map) is raised to ``p_max_kpa``
(default 100 kPa) so that postures holding at 70 kPa are admissible, as in the paper.

    python scripts/experiments/hold_test.py arm=n3 per_bin=3
    python scripts/experiments/hold_test.py arm=n3 per_bin=3 damp_L=0 modes=false
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import arm, arm_n, creatable, key, parse, refuse_committed
from hybridrl.layouts import StateLayout
from hybridrl.plant import collision_report, forward_kinematics, mass_matrix, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow
from hybridrl.plant.linearize import (discretize, equilibrium_state, holding_inputs,
                                      linearize_full, linearize_slow, slow_state_indices)
from hybridrl.teachers.qp import terminal_weight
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
        d = (forward_kinematics(p, StateLayout(p.n).take(x, "q")) - goal).norm(dim=-1)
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
    s = StateLayout(p.n).segments(x).clone()
    rows = torch.arange(q.shape[0])
    L = s[rows, k, 2]
    s[rows, k, 2] = torch.where(L + kick <= p.L_max, L + kick, L - kick)  # kick into the box
    x = s.flatten(-2)
    peak = torch.zeros(q.shape[0], dtype=torch.float64)
    for _ in range(steps):
        s = StateLayout(p.n).segments(x)
        mdot = feedback_linearizing_flow(p, s[..., 2], s[..., 3], s[..., 4], P0)
        tau = tau0 - kp * (s[..., 0] - q[..., 0::2]) - kd * s[..., 1]
        x = step(p, x, torch.stack([tau, mdot], -1).flatten(-2))
        d = (forward_kinematics(p, StateLayout(p.n).take(x, "q")) - goal).norm(dim=-1)
        peak = torch.maximum(peak, d)
    return 1e3 * peak


# per-segment state scale [theta, theta', L, L', P, z] (rad, rad/s, m, m/s, Pa, rad): a 1 mrad,
# 1 mm, 1 kPa deviation (and the ~1 rad of Bouc-Wen z that a 1 mm stroke winds up, eq. 3) weigh
# alike when an eigenvector's share on a group of states is measured
STATE_SCALE = (1e-3, 1e-2, 1e-3, 1e-2, 1e3, 1.0)


def _modes(lam: np.ndarray, T: float, W: np.ndarray, rows) -> list:
    """Discrete eigenvalues lam [m] (eigenvectors W [6N, m]) at step T -> continuous
    s = ln(lam) / T as rows (frequency Hz, damping ratio, |lam|, share of the scaled
    eigenvector on the states ``rows``, share on the Bouc-Wen states z, lam itself)."""
    s = np.log(lam.astype(complex)) / T
    n = W.shape[0] // 6
    V = np.abs(W / np.tile(STATE_SCALE, n)[:, None]) ** 2
    out = []
    for j, sj in enumerate(s):
        w = abs(sj)
        out.append((w / (2 * np.pi), -sj.real / w if w > 0 else 1.0, abs(lam[j]),
                    float(V[rows, j].sum() / V[:, j].sum()),
                    float(V[5::6, j].sum() / V[:, j].sum()), complex(lam[j])))
    return out


def linear_loops(p, q, omega: float = 20.0, zeta: float = 1.0, lambda_P: float = 50.0):
    """The hold test's two loops, linearized at the static equilibrium of q [2N] (float64).

    Plant: ``linearize_full`` at (x*, u* = [tau_0, 0]) (eq. 5 with eq. 4, 6N states), zero-order
    hold at dt.  Inner loop: the feedback-linearizing flow (``feedback_linearizing_flow``,
    lambda_P) linearized in (x, P_cmd), evaluated at the start of each dt step as the plant
    does, so that per step x+ = Phi_in x + Gam_tau dtau + Gam_P dP_cmd.

    * ``open``: valves closed (mdot = 0), joints on the inertia-scaled PD of ``ring``: the
      bare bellows mode (mass on crease spring + air spring, eqs. 2 and 4); poles per dt step.
    * ``ring``: the ring test's loop (outer QP removed): P_cmd = P_0, joints on the
      inertia-scaled PD of ``ring``; poles per dt step.
    * ``mpc``: the MPC's linear law where no box binds: the DARE gain K of its own
      (Ad, Bd, Q, R) on the slow model (``linearize_slow``, Ts, Q_f = DARE, so the receding-
      horizon first move equals the LQ law; the affine correction is second order at the
      reference), du = -K x_slow every Ts, held, the inner loop closed every dt; the lifted
      map over one outer period Ts, Phi_mpc = Phi_in^m - sum_j Phi_in^j Gam K C_slow.

    Returns {"open", "ring", "mpc": modes, "holding_kpa": peak P_0}: modes as ``_modes`` rows,
    the share counted on the bellows' [L, L', P] states.
    """
    n, dt = p.n, p.dt
    qd = q.to(torch.float64)
    x0, u0 = equilibrium_state(p, qd)
    tau0, P0 = holding_inputs(p, qd)
    A, B = linearize_full(p, x0, u0)
    Ad, Bd = (t.numpy() for t in discretize(A, B, dt))

    def flow(x, P_cmd):
        s = StateLayout(n).segments(x)
        return feedback_linearizing_flow(p, s[..., 2], s[..., 3], s[..., 4], P_cmd, lambda_P)

    F_x, F_c = (t.numpy() for t in torch.func.jacrev(flow, argnums=(0, 1))(x0, P0))
    B_tau, B_m = Bd[:, 0::2], Bd[:, 1::2]
    Phi_in = Ad + B_m @ F_x
    G_tau, G_P = B_tau, B_m @ F_c
    bell = StateLayout(n).indices("L", "L_dot", "P")  # the bellows' L, L', P
    # ring: joint PD scaled by M_ii (as ``ring``)
    Mii = torch.diagonal(mass_matrix(p, qd), dim1=-2, dim2=-1)[0::2].numpy()
    Kr = np.zeros((n, p.nx))
    lay = StateLayout(n)
    Kr[range(n), lay.theta] = omega**2 * Mii
    Kr[range(n), lay.theta_dot] = 2 * zeta * omega * Mii
    Phi_ring = Phi_in - G_tau @ Kr
    lam, W = np.linalg.eig(Phi_ring)
    ring_modes = _modes(lam, dt, W, bell)
    lam, W = np.linalg.eig(Ad - G_tau @ Kr)  # valves closed (mdot = 0): the bare bellows mode
    open_modes = _modes(lam, dt, W, bell)
    # MPC: the outer LQ law at Ts on the slow model
    mpc = TwoTimescaleMPC(p)
    As, Bs, _, _ = linearize_slow(p, qd)
    Ads, Bds = (t.numpy() for t in discretize(As, Bs, mpc.Ts))
    S = np.diag(mpc._p_scale)
    Pf, _ = terminal_weight(Ads, Bds @ S, mpc.Q, S @ mpc.R @ S, "dare")
    Bss, Rs = Bds @ S, S @ mpc.R @ S
    K = S @ np.linalg.solve(Rs + Bss.T @ Pf @ Bss, Bss.T @ Pf @ Ads)  # [2N, 4N] SI
    C = np.zeros((4 * n, p.nx))
    C[np.arange(4 * n), slow_state_indices(p)] = 1.0
    G = np.zeros((p.nx, p.nq))
    G[:, 0::2], G[:, 1::2] = G_tau, G_P
    m = mpc.every
    Phi_m, Acc = np.eye(p.nx), np.zeros((p.nx, p.nx))
    for _ in range(m):
        Acc = Phi_in @ Acc + np.eye(p.nx)
        Phi_m = Phi_in @ Phi_m
    Phi_mpc = Phi_m - Acc @ G @ K @ C
    lam, W = np.linalg.eig(Phi_mpc)
    return {"open": open_modes, "ring": ring_modes, "mpc": _modes(lam, mpc.Ts, W, bell),
            "holding_kpa": float(P0.max() / 1e3)}


def summarize_modes(lin: dict) -> dict:
    """Per loop: the least-damped oscillatory mode (above 0.5 Hz) -- frequency, damping ratio,
    its share on the bellows' [L, L', P] --, the least-damped *bellows* mode (share > 50 %) and
    the largest |lam| of the modes other than the
    neutral ones (|lam - 1| < 1e-6: z integrates the twist rate, eq. 3, so at rest z - c L is
    conserved per bellows and the linearization has N modes at lam = 1, the hysteresis
    memory, which carry no oscillation; with the valves closed N more, the trapped air mass,
    eq. 4 with mdot = 0).  A loop that could sustain a ring about the
    equilibrium in its linear range has a mode on or beyond the unit circle; a well-damped loop
    settles any small one."""
    out = {"holding_kpa": lin["holding_kpa"]}
    for name in ("open", "ring", "mpc"):
        rows = [r for r in lin[name] if abs(r[5] - 1.0) >= 1e-6]
        osc = [r for r in rows if r[0] > 0.5]
        r = min(osc, key=lambda r: r[1])
        b = min([m for m in osc if m[3] > 0.5] or osc, key=lambda r: r[1])
        out.update({f"{name}_least_damped_hz": float(r[0]), f"{name}_least_damped_zeta": float(r[1]),
                    f"{name}_least_damped_bellows_share": float(r[3]),
                    f"{name}_bellows_mode_hz": float(b[0]), f"{name}_bellows_mode_zeta": float(b[1]),
                    f"{name}_neutral_modes": len(lin[name]) - len(rows),
                    f"{name}_spectral_radius": float(max(m[2] for m in rows))})
    return out


@dataclass
class Keys:
    arm: str = arm("n3")
    per_bin: int = key(ge=1, default=3)
    steps: int = key(ge=1, default=500)
    seed: int = key(ge=0, default=0)
    p_max_kpa: float = key(gt=0, default=100.0)
    table: Optional[str] = key(check=creatable, null="no file", default=None)
    # bellows viscous damping B_damp on L (N s/m) of plant and controller model alike (study)
    damp_L: Optional[float] = key(ge=0, null="the preset's", default=None)
    # false: skip the linear analysis (bellows mode, closed-loop poles per goal)
    modes: bool = key(default=True)
    overwrite: bool = key(default=False)


def main(argv=None):
    cfg = parse("hold_test.py", Keys, argv, __doc__,
                lambda c: refuse_committed(c, "table", c["table"]))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    torch.set_num_threads(1)
    over = {} if a.damp_L is None else {"damp_L": a.damp_L}
    p = presets(a.n, P_max=a.p_max_kpa * 1e3, **over)
    goals = pick_goals(p, a.per_bin, a.seed)
    rows = []
    for b in tqdm(BINS_KPA, desc="hold test", file=sys.stderr):
        q = goals[b]
        held, peak, fails = hold(p, q, a.steps, 0.010)
        rg = ring(p, q, a.steps)
        modes = [summarize_modes(linear_loops(p, qi)) for qi in q] if a.modes else []
        rows.append({"bin_kpa": b, "held": int(held.sum()), "goals": int(q.shape[0]),
                     "peak_excursion_mm": [round(float(v), 2) for v in peak],
                     "ring_after_1mm_kick_mm": [round(float(v), 2) for v in rg],
                     "modes": modes,
                     "qp_failures": int(fails)})
    lines = ["| Holding pressure | Held (paper) | Held (ours) | Peak excursion (mm) | "
             "Ring after 1 mm kick (mm), paper | ours |", "|---|---|---|---|---|---|"]
    paper = {30.0: ("3/3", "1.2-1.6"), 50.0: ("1/3", "3.8-13.2"), 70.0: ("1/3", "7.6-13.4")}
    for r in rows:
        pk, rg = r["peak_excursion_mm"], r["ring_after_1mm_kick_mm"]
        lines.append(f"| {r['bin_kpa']:.0f} kPa | {paper[r['bin_kpa']][0]} | {r['held']}/{r['goals']} | "
                     f"{min(pk):.1f}-{max(pk):.1f} | {paper[r['bin_kpa']][1]} | "
                     f"{min(rg):.1f}-{max(rg):.1f} |")
    if a.modes:
        lines += ["", "| Holding pressure | goals' peak P_0 (kPa) | bellows mode, valves closed: Hz, zeta | "
                  "ring loop (inner loop, no QP): bellows mode Hz, zeta; max abs(lam) per dt | "
                  "MPC loop (linear law, lifted at Ts): least-damped Hz, zeta; max abs(lam) per Ts |",
                  "|---|---|---|---|---|"]

        def rng(ms, key, fmt):
            v = [m[key] for m in ms]
            return f"{fmt.format(min(v))}-{fmt.format(max(v))}"

        for r in rows:
            ms = r["modes"]
            lines.append(
                f"| {r['bin_kpa']:.0f} kPa | {rng(ms, 'holding_kpa', '{:.1f}')} | "
                f"{rng(ms, 'open_bellows_mode_hz', '{:.1f}')} Hz, {rng(ms, 'open_bellows_mode_zeta', '{:.3f}')} | "
                f"{rng(ms, 'ring_bellows_mode_hz', '{:.1f}')} Hz, {rng(ms, 'ring_bellows_mode_zeta', '{:.3f}')}; "
                f"{rng(ms, 'ring_spectral_radius', '{:.4f}')} | "
                f"{rng(ms, 'mpc_least_damped_hz', '{:.1f}')} Hz, {rng(ms, 'mpc_least_damped_zeta', '{:.3f}')}; "
                f"{rng(ms, 'mpc_spectral_radius', '{:.4f}')} |")
    table = "\n".join(lines)
    print(table, file=sys.stderr)
    if a.table:
        Path(a.table).write_text(table + "\n")
    out = {"n": a.n, "p_max_kpa": a.p_max_kpa, "damp_L": p.damp_L, "steps": a.steps,
           "rows": rows, "table_md": table}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    run_main(main)
