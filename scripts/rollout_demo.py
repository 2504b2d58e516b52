"""Main job until the training pipeline exists: a short batched rollout of the arm.

Runs B envs of the N-segment plant for T steps from home toward random collision-free
configurations under a simple controller (joint PD + gravity/elastic feedforward on the torques,
a PD on the bellows length feeding the feedback-linearizing pressure loop), and prints what it
did: final joint and end-effector errors, pressure range, collisions, wall time.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tqdm import trange

from hybridrl.plant import collision_report, forward_kinematics, joint_limits, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow
from hybridrl.plant.dynamics import join_state, split_state
from hybridrl.plant.linearize import equilibrium_state, holding_inputs


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=3, help="number of segments (1..5)")
    ap.add_argument("--batch", type=int, default=256, help="number of envs stepped at once")
    ap.add_argument("--steps", type=int, default=400, help="5 ms steps per rollout")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    p = presets(a.n)
    dtype = torch.float32
    lo, hi = joint_limits(p, margin=0.3)
    B = a.batch
    theta_t = torch.rand(B, p.n) * (torch.tensor(hi) - torch.tensor(lo)) * 0.5 + torch.tensor(lo) * 0.5
    L_t = p.L_rest + torch.rand(B, p.n) * 0.010
    q_t = torch.stack([theta_t, L_t], -1).flatten(-2).to(dtype)
    q_home = torch.tensor([0.0, p.L_rest] * p.n, dtype=dtype).expand(B, -1)
    x, _ = equilibrium_state(p, q_home.double())
    x = x.to(dtype)
    tau0, P0 = holding_inputs(p, q_t.double())
    tau0, P0 = tau0.to(dtype), P0.to(dtype).clamp(0, p.P_max)
    t0 = time.perf_counter()
    for _ in trange(a.steps, desc="rollout", unit="step"):
        q, qd, P, z = split_state(p, x)
        e_th, e_L = q_t[:, 0::2] - q[:, 0::2], q_t[:, 1::2] - q[:, 1::2]
        tau = (tau0 + 20.0 * e_th - 2.0 * qd[:, 0::2]).clamp(-p.tau_max, p.tau_max)
        P_cmd = (P0 + 2e6 * e_L - 2e4 * qd[:, 1::2]).clamp(0.0, p.P_max)
        mdot = feedback_linearizing_flow(p, q[:, 1::2], qd[:, 1::2], P, P_cmd)
        u = torch.stack([tau, mdot], -1).flatten(-2)
        x = step(p, x, u)
    wall = time.perf_counter() - t0
    q, qd, P, z = split_state(p, x)
    ee_err = (forward_kinematics(p, q) - forward_kinematics(p, q_t)).norm(dim=-1)
    adj, non = collision_report(p, q)
    out = {
        "n": p.n, "batch": B, "steps": a.steps, "wall_s": round(wall, 3),
        "env_steps_per_s": round(B * a.steps / wall),
        "rms_joint_error_rad": (q[:, 0::2] - q_t[:, 0::2]).pow(2).mean().sqrt().item(),
        "rms_length_error_mm": 1e3 * (q[:, 1::2] - q_t[:, 1::2]).pow(2).mean().sqrt().item(),
        "median_ee_error_mm": 1e3 * ee_err.median().item(),
        "pressure_kpa_range": [P.min().item() / 1e3, P.max().item() / 1e3],
        "collisions": int((adj | non).sum()),
        "finite": bool(torch.isfinite(x).all()),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
