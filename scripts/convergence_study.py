"""Convergence study of the plant integrator (``hybridrl.plant.step``): substeps x rigid_every.

Against a fine reference (``--ref-substeps`` substeps, rigid terms every substep, float64) it
measures, on representative trajectories,

* closed loop: random targets q* held by a gravity-feedforward PD on the torques and a length
  PD feeding the feedback-linearizing pressure loop (``feedback_linearizing_flow``), from rest
  at the home posture (``--t-end`` seconds);
* free motion: random postures and velocities, torques zero, valves shut (same duration);
* energy: the conservative model (alpha = 1, no damping, valves shut) in free motion for
  ``--t-energy`` seconds: drift of ``energy(p, x)`` relative to the largest kinetic energy of
  the run (the mechanical energy that sloshes between kinetic and potential forms);

the largest error over the run of theta (rad), L (mm), P (kPa) and z, for every setting, and
the wall time of one step at batch 4096 in float32 on one thread.  The cheapest setting whose
errors are all below the tolerances is reported as ``choice``.

    python scripts/convergence_study.py --n 3          # prints one JSON object last
"""

from __future__ import annotations

import argparse
import json
import math
import time

import torch
from tqdm import tqdm

from hybridrl.plant import energy, mass_matrix, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow
from hybridrl.plant.dynamics import join_state, split_state
from hybridrl.plant.linearize import equilibrium_state, holding_inputs

SUBSTEPS = (1, 2, 4, 5, 10, 20)
EVERY = (1, 2, 5)
TOL = {"theta_rad": 1e-3, "L_mm": 0.05, "P_kpa": 0.5, "z": 0.05, "energy_rel": 0.01}


def targets(p, B, g):
    """Random configurations: yaw in +-1 rad, pitch in +-0.8 rad, L in [58, 75] mm.  [B, 2N]."""
    q = torch.empty(B, p.nq, dtype=torch.float64)
    for i in range(p.n):
        lim = 0.8 if p.is_pitch(i) else 1.0
        q[:, 2 * i] = (torch.rand(B, generator=g, dtype=torch.float64) * 2 - 1) * lim
        q[:, 2 * i + 1] = 0.058 + 0.017 * torch.rand(B, generator=g, dtype=torch.float64)
    return q


class Controller:
    """Gravity-feedforward PD on tau; length PD -> P_cmd -> feedback-linearizing flow.

    Gains from the diagonal of M(q*): critically damped joints at ``w_theta`` rad/s and
    lengths at ``w_L`` rad/s (below the inner pressure loop's lambda_P = 50 1/s).
    """

    def __init__(self, p, q_star, w_theta=15.0, w_L=10.0):
        self.p, self.q_star = p, q_star
        self.tau0, self.P0 = holding_inputs(p, q_star)
        Mii = mass_matrix(p, q_star).diagonal(dim1=-2, dim2=-1)
        self.kp, self.kd = Mii[:, 0::2] * w_theta**2, Mii[:, 0::2] * 2 * w_theta
        self.kp_L = Mii[:, 1::2] * w_L**2 / p.area
        self.kd_L = Mii[:, 1::2] * 2 * w_L / p.area

    def __call__(self, x):
        p = self.p
        q, qd, P, z = split_state(p, x.to(torch.float64))
        th, L, thd, Ld = q[:, 0::2], q[:, 1::2], qd[:, 0::2], qd[:, 1::2]
        tau = self.tau0 + self.kp * (self.q_star[:, 0::2] - th) - self.kd * thd
        P_cmd = (self.P0 + self.kp_L * (self.q_star[:, 1::2] - L) - self.kd_L * Ld).clamp(0.0, p.P_max)
        mdot = feedback_linearizing_flow(p, L, Ld, P, P_cmd)
        return torch.stack([tau, mdot], -1).flatten(-2).to(x.dtype)


def rollout(p, x0, policy, steps, k, every, dtype=torch.float64, with_energy=False):
    """States every control step [steps + 1, B, 6N] (float64) and energies [steps + 1, B]."""
    x = x0.to(dtype)
    xs, es = [x0.to(torch.float64)], []
    if with_energy:
        es.append(energy(p, x0.to(torch.float64)))
    for _ in range(steps):
        u = policy(x)
        x = step(p, x, u, substeps=k, rigid_every=every)
        x64 = x.to(torch.float64)
        xs.append(x64)
        if with_energy:
            es.append(energy(p, x64))
    return torch.stack(xs), (torch.stack(es) if with_energy else None)


def errors(xs, ref, p):
    """Largest error over time and batch of theta (rad), L (mm), P (kPa), z."""
    d = (xs - ref).abs().nan_to_num(float("inf")).unflatten(-1, (p.n, 6))
    return {"theta_rad": d[..., 0].max().item(), "L_mm": 1e3 * d[..., 2].max().item(),
            "P_kpa": 1e-3 * d[..., 4].max().item(), "z": d[..., 5].max().item()}


def time_step(p, k, every, B=4096, reps=5):
    q = torch.zeros(p.nq, dtype=torch.float64)
    q[1::2] = p.L_rest
    x, u = equilibrium_state(p, q)
    x = x.float().expand(B, -1).contiguous()
    u = u.float().expand(B, -1).contiguous()
    step(p, x, u, substeps=k, rigid_every=every)
    best = math.inf
    for _ in range(reps):
        t = time.perf_counter()
        step(p, x, u, substeps=k, rigid_every=every)
        best = min(best, time.perf_counter() - t)
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--batch", type=int, default=16, help="trajectories per scenario")
    ap.add_argument("--t-end", type=float, default=1.0, help="s, closed-loop and free-motion runs")
    ap.add_argument("--t-energy", type=float, default=2.0, help="s, conservative-model run")
    ap.add_argument("--ref-substeps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-timing", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    p = presets(args.n)
    g = torch.Generator().manual_seed(args.seed)
    B = args.batch
    steps = round(args.t_end / p.dt)
    steps_e = round(args.t_energy / p.dt)

    # closed loop (first half of the batch) and free motion with valves shut (second half)
    q_home = torch.zeros(B, p.nq, dtype=torch.float64)
    q_home[:, 1::2] = p.L_rest
    x_cl, _ = equilibrium_state(p, q_home)
    x_cl[:, 4::6] = x_cl[:, 4::6].clamp(0.0, p.P_max)
    ctrl = Controller(p, targets(p, B, g))
    q_f = targets(p, B, g)
    x_f, _ = equilibrium_state(p, q_f)
    x_f = x_f.clone()
    x_f[:, 1::6] = 0.5 * torch.randn(B, p.n, generator=g, dtype=torch.float64)  # theta' rad/s
    x_f[:, 3::6] = 0.02 * torch.randn(B, p.n, generator=g, dtype=torch.float64)  # L' m/s
    x_f[:, 4::6] = x_f[:, 4::6].clamp(0.0, p.P_max)
    x_f[:, 5::6] = 0.4 * torch.rand(B, p.n, generator=g, dtype=torch.float64) - 0.2
    x0 = torch.cat([x_cl, x_f])

    def policy(x):
        u = torch.zeros_like(x[:, : p.nq])
        u[:B] = ctrl(x[:B])
        return u

    # conservative model: alpha = 1, no damping, valves shut, torques zero
    pc = p.replace(alpha=1.0, damp_L=0.0, damp_theta=(0.0,) * p.n)
    q_e = targets(pc, B, g)
    q_e[:, 1::2] = 0.062 + 0.008 * torch.rand(B, p.n, generator=g, dtype=torch.float64)
    x_e, _ = equilibrium_state(pc, q_e)
    qd_e = torch.zeros(B, p.nq, dtype=torch.float64)
    qd_e[:, 0::2] = 0.5 * torch.randn(B, p.n, generator=g, dtype=torch.float64)
    qd_e[:, 1::2] = 0.01 * torch.randn(B, p.n, generator=g, dtype=torch.float64)
    qe, _, Pe, ze = split_state(pc, x_e)
    x_e = join_state(pc, qe, qd_e, Pe, ze)

    def zero(x):
        return torch.zeros_like(x[:, : p.nq])

    settings = [(k, e) for k in SUBSTEPS for e in sorted(set(EVERY + (k,))) if e <= k]
    bar = tqdm(total=2 + len(settings), desc="convergence")
    ref, _ = rollout(p, x0, policy, steps, args.ref_substeps, 1)
    bar.update()
    ref_e, E_ref = rollout(pc, x_e, zero, steps_e, args.ref_substeps, 1, with_energy=True)
    bar.update()
    T_scale = []
    for xs in ref_e:
        q, qd, _, _ = split_state(pc, xs)
        M = mass_matrix(pc, q)
        T_scale.append(0.5 * (qd.unsqueeze(-2) @ M @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1))
    T_max = torch.stack(T_scale).amax(0)  # [B]
    ref_drift = ((E_ref - E_ref[0]).abs().amax(0) / T_max).max().item()

    rows = []
    for k, e in settings:
        xs, _ = rollout(p, x0, policy, steps, k, e)
        xs_e, E = rollout(pc, x_e, zero, steps_e, k, e, with_energy=True)
        err_cl = errors(xs[:, :B], ref[:, :B], p)
        err_f = errors(xs[:, B:], ref[:, B:], p)
        drift = ((E - E[0]).abs().amax(0) / T_max).nan_to_num(float("inf")).max().item()
        row = {"substeps": k, "rigid_every": e,
               "closed_loop": err_cl, "free": err_f, "energy_rel": drift,
               "ms_per_step_b4096": None if args.no_timing else 1e3 * time_step(p, k, e)}
        worst = {key: max(err_cl[key], err_f[key]) for key in ("theta_rad", "L_mm", "P_kpa", "z")}
        worst["energy_rel"] = drift
        row["ok"] = all(worst[key] < TOL[key] for key in TOL)
        rows.append(row)
        bar.update()
    bar.close()
    ok = [r for r in rows if r["ok"]]
    if ok and not args.no_timing:
        choice = min(ok, key=lambda r: r["ms_per_step_b4096"])
    elif ok:
        choice = min(ok, key=lambda r: r["substeps"] * (1 + 4 / r["rigid_every"]))
    else:
        choice = None
    # the chosen setting in float32 against the float64 reference
    f32 = None
    if choice is not None:
        xs32, _ = rollout(p, x0, policy, steps, choice["substeps"], choice["rigid_every"],
                          dtype=torch.float32)
        f32 = {"closed_loop": errors(xs32[:, :B], ref[:, :B], p),
               "free": errors(xs32[:, B:], ref[:, B:], p)}
    out = {"n": p.n, "batch": B, "t_end_s": args.t_end, "t_energy_s": args.t_energy,
           "reference": {"substeps": args.ref_substeps, "rigid_every": 1, "dtype": "float64",
                         "energy_rel": ref_drift},
           "tolerances": TOL, "rows": rows,
           "choice": None if choice is None else {"substeps": choice["substeps"],
                                                  "rigid_every": choice["rigid_every"]},
           "choice_float32": f32, "threads": torch.get_num_threads()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
