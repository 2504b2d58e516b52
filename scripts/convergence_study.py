"""Convergence study of the plant integrator (``hybridrl.plant.step``): substeps x rigid_every.

Against a fine reference (``ref_substeps`` substeps, rigid terms every substep, float64) it
measures, on representative trajectories,

* closed loop: random targets q* held by a gravity-feedforward PD on the torques and a length
  PD feeding the feedback-linearizing pressure loop (``feedback_linearizing_flow``), from rest
  at the home posture (``t_end`` seconds);
* free motion: random postures at rest with their holding pressures, kicked (theta' ~ 0.3 rad/s,
  L' ~ 1 cm/s), the joints held by the same PD, the valves shut (same duration): the bellows
  modes ring freely;
* energy: the conservative model (alpha = 1, no damping, valves shut, no torque, g = 0 so that
  the chain neither falls onto the stops nor diverges like an inverted pendulum) kicked the same
  way, for ``t_energy`` seconds: drift of energy(p, x) relative to the largest kinetic energy
  of the run;

the error of theta (rad), L (mm), P (kPa) and z at the end of the run (``final``, the figure the
choice is made on) and the largest error over the run (``max``), for every setting, with its
cost: torch ops dispatched per step (deterministic) and the CPU time of one step at batch 4096
in float32 on one thread (noisy on a shared machine).  The cheapest setting by ops whose final
errors are all below the tolerances is reported as ``choice``.

    python scripts/convergence_study.py arm=n3          # prints one JSON object last
    python scripts/convergence_study.py table=out.json  # that object as a markdown table
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Optional

import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, existing_file, key, parse
from hybridrl.plant import energy, mass_matrix, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow
from hybridrl.plant.dynamics import split_state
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


def rollout(p, x0, policy, steps, k, every, dtype=torch.float64, energy_fn=None):
    """States every control step [steps + 1, B, 6N] (float64) and energies [steps + 1, B]."""
    x = x0.to(dtype)
    xs, es = [x0.to(torch.float64)], []
    if energy_fn is not None:
        es.append(energy_fn(x0.to(torch.float64)))
    for _ in range(steps):
        u = policy(x)
        x = step(p, x, u, substeps=k, rigid_every=every)
        x64 = x.to(torch.float64)
        xs.append(x64)
        if energy_fn is not None:
            es.append(energy_fn(x64))
    return torch.stack(xs), (torch.stack(es) if energy_fn is not None else None)


def errors(xs, ref, p):
    """Error of theta (rad), L (mm), P (kPa), z at the end ("final") and over the run ("max")."""
    d = (xs - ref).abs().nan_to_num(float("inf")).unflatten(-1, (p.n, 6))
    out = {}
    for tag, dd in (("final", d[-1]), ("max", d.amax(0))):
        out[tag] = {"theta_rad": dd[..., 0].max().item(), "L_mm": 1e3 * dd[..., 2].max().item(),
                    "P_kpa": 1e-3 * dd[..., 4].max().item(), "z": dd[..., 5].max().item()}
    return out


def _state(p, B):
    q = torch.zeros(p.nq, dtype=torch.float64)
    q[1::2] = p.L_rest
    x, u = equilibrium_state(p, q)
    return x.float().expand(B, -1).contiguous(), u.float().expand(B, -1).contiguous()


def time_step(p, k, every, B=4096, reps=3):
    x, u = _state(p, B)
    step(p, x, u, substeps=k, rigid_every=every)
    best = math.inf
    for _ in range(reps):
        t = time.process_time()
        step(p, x, u, substeps=k, rigid_every=every)
        best = min(best, time.process_time() - t)
    return best


def count_ops(p, k, every):
    """Top-level torch ops dispatched by one step at batch 1 (the cost at small batch)."""
    from torch.profiler import profile
    x, u = _state(p, 1)
    step(p, x, u, substeps=k, rigid_every=every)
    with profile() as prof:
        step(p, x, u, substeps=k, rigid_every=every)
    return sum(1 for e in prof.events() if e.name.startswith("aten::")
               and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::")))


def markdown_table(out: dict) -> str:
    """The study's rows as a markdown table (final errors: worst of closed loop and free motion)."""
    lines = ["| substeps | rigid_every | theta (rad) | L (mm) | P (kPa) | z | theta max (rad) | "
             "L max (mm) | energy drift | ops/step | CPU ms/step B=4096 | ok |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|:-:|"]
    for r in out["rows"]:
        fin = {k: max(r["closed_loop"]["final"][k], r["free"]["final"][k]) for k in TOL if k != "energy_rel"}
        mx = {k: max(r["closed_loop"]["max"][k], r["free"]["max"][k]) for k in ("theta_rad", "L_mm")}
        ms = r.get("cpu_ms_per_step_b4096")
        lines.append(f"| {r['substeps']} | {r['rigid_every']} | {fin['theta_rad']:.2g} | {fin['L_mm']:.2g} | "
                     f"{fin['P_kpa']:.2g} | {fin['z']:.2g} | {mx['theta_rad']:.2g} | {mx['L_mm']:.2g} | "
                     f"{r['energy_rel']:.2g} | {r['ops_per_step']} | "
                     f"{'-' if ms is None else f'{ms:.1f}'} | {'yes' if r['ok'] else 'no'} |")
    return "\n".join(lines)


@dataclass
class Keys:
    arm: str = arm("n3", ARMS_ANY)
    batch: int = key(ge=1, default=16)  # trajectories per scenario
    t_end: float = key(gt=0, default=1.0)  # s, closed-loop and free-motion runs
    t_energy: float = key(gt=0, default=2.0)  # s, conservative-model run
    ref_substeps: int = key(ge=1, default=200)
    seed: int = key(ge=0, default=0)
    threads: int = key(ge=1, default=1)
    timing: bool = key(default=True)  # false: no CPU time per step
    # a saved run (its last line, the JSON object) printed as a markdown table; nothing runs
    table: Optional[str] = key(check=existing_file, null="run the study", default=None)


def main(argv=None):
    cfg = parse("convergence_study.py", Keys, argv, __doc__)
    if cfg is None:
        return
    if cfg["table"]:  # format a saved run
        with open(cfg["table"]) as fh:
            print(markdown_table(json.loads(fh.read().strip().splitlines()[-1])))
        return
    args = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]), no_timing=not cfg["timing"])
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

    def kicked(pp, q):
        x, u = equilibrium_state(pp, q)
        x = x.clone()
        x[:, 1::6] += 0.3 * torch.randn(B, pp.n, generator=g, dtype=torch.float64)  # rad/s
        x[:, 3::6] += 0.01 * torch.randn(B, pp.n, generator=g, dtype=torch.float64)  # m/s
        return x, u

    q_f = targets(p, B, g)
    x_f, _ = kicked(p, q_f)
    ctrl_f = Controller(p, q_f)
    x0 = torch.cat([x_cl, x_f])

    def policy(x):
        u_cl, u_f = ctrl(x[:B]), ctrl_f(x[B:])
        u_f[:, 1::2] = 0.0  # valves shut: the bellows ring freely
        return torch.cat([u_cl, u_f])

    # conservative model: alpha = 1, no damping, valves shut, no torque; without gravity, so that
    # the chain neither falls onto the stops nor diverges like an inverted pendulum
    pc = p.replace(alpha=1.0, damp_L=0.0, damp_theta=(0.0,) * p.n, g=0.0)
    q_e = targets(pc, B, g)
    q_e[:, 1::2] = 0.060 + 0.010 * torch.rand(B, p.n, generator=g, dtype=torch.float64)
    x_e, u_e = kicked(pc, q_e)

    def hold(x):
        return torch.zeros(x.shape[0], pc.nq, dtype=x.dtype)

    def energy_c(x):
        return energy(pc, x)

    settings = [(k, e) for k in SUBSTEPS for e in sorted(set(EVERY + (k,))) if e <= k]
    bar = tqdm(total=2 + len(settings), desc="convergence")
    ref, _ = rollout(p, x0, policy, steps, args.ref_substeps, 1)
    bar.update()
    ref_e, E_ref = rollout(pc, x_e, hold, steps_e, args.ref_substeps, 1, energy_fn=energy_c)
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
        xs_e, E = rollout(pc, x_e, hold, steps_e, k, e, energy_fn=energy_c)
        err_cl = errors(xs[:, :B], ref[:, :B], p)
        err_f = errors(xs[:, B:], ref[:, B:], p)
        drift = ((E - E[0]).abs().amax(0) / T_max).nan_to_num(float("inf")).max().item()
        row = {"substeps": k, "rigid_every": e, "closed_loop": err_cl, "free": err_f,
               "energy_rel": drift, "ops_per_step": count_ops(p, k, e),
               "cpu_ms_per_step_b4096": None if args.no_timing else 1e3 * time_step(p, k, e)}
        worst = {key: max(err_cl["final"][key], err_f["final"][key]) for key in ("theta_rad", "L_mm", "P_kpa", "z")}
        worst["energy_rel"] = drift
        row["ok"] = all(worst[key] < TOL[key] for key in TOL)
        rows.append(row)
        bar.update()
    bar.close()
    ok = [r for r in rows if r["ok"]]
    choice = min(ok, key=lambda r: r["ops_per_step"]) if ok else None
    # the chosen setting in float32 against the float64 reference
    f32 = None
    if choice is not None:
        xs32, _ = rollout(p, x0, policy, steps, choice["substeps"], choice["rigid_every"],
                          dtype=torch.float32)
        f32 = {"closed_loop": errors(xs32[:, :B], ref[:, :B], p)["final"],
               "free": errors(xs32[:, B:], ref[:, B:], p)["final"]}
    out = {"n": p.n, "batch": B, "t_end_s": args.t_end, "t_energy_s": args.t_energy,
           "reference": {"substeps": args.ref_substeps, "rigid_every": 1, "dtype": "float64",
                         "energy_rel": ref_drift},
           "tolerances": TOL, "rows": rows,
           "choice": None if choice is None else {"substeps": choice["substeps"],
                                                  "rigid_every": choice["rigid_every"]},
           "choice_float32": f32, "threads": torch.get_num_threads()}
    print(json.dumps(out))


if __name__ == "__main__":
    run_main(main)
