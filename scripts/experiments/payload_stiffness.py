"""Why the paper's MPC lets a tip payload sag the pitch joint, measured (issue 14, item 1).

    python scripts/experiments/payload_stiffness.py arm=n2 goals=200 episodes=32 \\
        out=docs/payload_stiffness_n2.json overwrite=true

Part 1, linear (at every canonical goal of ``goals`` raw draws, seed ``seed``): the MPC's
unconstrained first move is the DARE gain of its own (Ad, Bd, Q, R) (``teachers.qp``:
Q_f = DARE, so the receding-horizon law is the infinite-horizon LQ law where no box binds), and

* ``K_pitch`` = d tau_pitch / d theta_pitch error of that gain (N m/rad), the loop's
  proportional stiffness; beside it the stiffness sqrt(Q_theta / R_tau) a continuous-time LQ
  design with the same weights would have;
* ``dG_pitch`` = G_theta,pitch(q; payload) - G_theta,pitch(q; nominal) (eq. 5): the tip load's
  gravity torque on the pitch joint, which the nominal feedforward does not contain;
* ``offset`` = the static pitch error of the linearized loaded plant (linearize_slow with the
  payload) under the nominal gain and feedforward, i.e. x_ss = (A_pl - B_pl K)^-1 B_pl du with
  du the missing holding input: the sag a controller without integral action keeps.

Part 2, closed loop (``episodes`` goals of the protocol, seed ``seed``, the loaded plant):
the teacher with and without the disturbance observer (``teachers.observer``): final pitch error
(median), the final pitch torque against tau_max, the largest |tau| along the episode, success.
Part 3 (``sweep_T=[0.1,0.02,0.01,0.005]``): the observer's filter time constant T_o against
settled success and collisions on the protocol (``sweep_episodes`` goals, seed ``seed``,
the loaded plant), as ``scripts/evaluate.py policy=teacher payload=...`` scores it.
Prints one JSON object last.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import numpy as np
import scipy.linalg as sla
import torch

from hybridrl.cli import run_main
from hybridrl.cli.args import arm, arm_n, creatable, key, parse, refuse_committed
from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.envs.goal_env import HybridArmEnv
from hybridrl.eval.protocol import evaluate
from hybridrl.plant import presets
from hybridrl.plant.linearize import discretize, holding_inputs, linearize_slow
from hybridrl.teachers.goal_teacher import canonicalize, make_teacher_policy
from hybridrl.teachers.mpc import TwoTimescaleMPC

ROOT = Path(__file__).resolve().parents[2]


def _q(a):
    a = np.asarray(a, dtype=float)
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def linear_part(n: int, payload: float, goals: int, seed: int) -> dict:
    p, pl = presets(n), presets(n, payload=payload)
    c = TwoTimescaleMPC(p)
    S = np.diag(c._p_scale)
    gen = torch.Generator().manual_seed(seed)
    p_goal, _ = GOAL_SAMPLERS["raw"](p).sample(goals, gen, dtype=torch.float64)
    q_all, ok = canonicalize(p, p_goal, "first", starts="yaw")
    pitch = [i for i in range(n) if p.is_pitch(i)]
    rows = []
    for q in q_all[ok]:
        q = q.clone()
        q[1::2] = q[1::2].clamp(p.L_min, p.L_max)
        A, B, _, _ = linearize_slow(p, q)
        Ad, Bd = (t.numpy() for t in discretize(A, B, c.Ts))
        Bs, Rs = Bd @ S, S @ c.R @ S
        P = sla.solve_discrete_are(Ad, Bs, c.Q, Rs)
        K = S @ np.linalg.solve(Rs + Bs.T @ P @ Bs, Bs.T @ P @ Ad)  # du = -K dx (SI)
        t0, P0 = holding_inputs(p, q)
        t1, P1 = holding_inputs(pl, q)
        du = np.stack([(t1 - t0).numpy(), (P1 - P0).numpy()], -1).reshape(-1)
        A2, B2, _, _ = linearize_slow(pl, q)
        A2, B2 = A2.numpy(), B2.numpy()
        x_ss = np.linalg.solve(A2 - B2 @ K, B2 @ du)  # 0 = (A2 - B2 K) x + B2 (-du)
        for i in pitch:
            rows.append((K[2 * i, 4 * i], float(t1[i] - t0[i]), x_ss[4 * i],
                         float(np.abs(x_ss[2::4]).max())))
    K_p, dG, off, offL = (np.array(v) for v in zip(*rows))
    w = c.Q[0, 0], c.R[0, 0]
    return {"goals_drawn": goals, "goals_canonical": int(ok.sum()), "pitch_joints": pitch,
            "weights": {"Q_theta": w[0], "R_tau": w[1], "Q_theta_dot": float(c.Q[1, 1])},
            "K_pitch_Nm_per_rad": _q(K_p),
            "K_continuous_same_weights_Nm_per_rad": float(np.sqrt(w[0] / w[1])),
            "dG_pitch_Nm": _q(np.abs(dG)), "tau_max_Nm": p.tau_max,
            "static_offset_pitch_rad": _q(np.abs(off)),
            "static_offset_L_mm": _q(offL * 1e3),
            "offset_over_dG_div_K": _q(np.abs(off) * K_p / np.maximum(np.abs(dG), 1e-12))}


def closed_loop_part(n: int, payload: float, episodes: int, seed: int, steps: int) -> dict:
    p, pl = presets(n), presets(n, payload=payload)
    pitch = [i for i in range(n) if p.is_pitch(i)]
    out = {}
    for name, obs in (("paper (no observer)", False), ("observer", True)):
        pol = make_teacher_policy(p, {"ik_starts": "yaw", "observer": obs}, "raw")
        env = HybridArmEnv(pl, batch_size=episodes, seed=seed, max_steps=steps,
                           goal_sampler=GOAL_SAMPLERS["raw"](p))
        td = env.reset()
        pol.reset(td)
        tau_abs = np.zeros((episodes, n))
        settled = np.zeros(episodes, dtype=bool)
        for _ in range(steps):
            a = pol.act(td)
            td.set("action", a)
            td = env.step(td).get("next")
            settled |= td.get("settled").squeeze(-1).numpy()
            tau_abs = np.maximum(tau_abs, pol.controller.last_tau.abs().numpy())
        x = td.get("state").double().unflatten(-1, (n, 6))
        err = (x[:, pitch, 0] - pol.q_goal[:, [2 * i for i in pitch]]).abs().numpy()
        tau_end = pol.controller.last_tau[:, pitch].abs().numpy()
        good = pol.goal_ok.numpy()
        out[name] = {"final_pitch_error_rad": _q(err[good]),
                     "final_pitch_tau_over_tau_max": _q(tau_end[good] / p.tau_max),
                     "max_tau_over_tau_max": _q(tau_abs[good].max(-1) / p.tau_max),
                     "settled_once": float(settled[good].mean()), "episodes": int(good.sum())}
    return out


def sweep_part(n: int, payload: float, T_list, episodes: int, seed: int) -> list:
    p, pl = presets(n), presets(n, payload=payload)
    rows = []
    for T in T_list:
        pol = make_teacher_policy(p, {"ik_starts": "yaw", "observer_T": T}, "raw")
        r = evaluate(pol, pl, episodes=episodes, seed=seed, goal_sampler=GOAL_SAMPLERS["raw"](p))
        rows.append({"T_o_s": T, "success": r.success["rate"], "collision": r.collision["rate"],
                     "episodes": episodes})
    return rows


@dataclass
class Keys:
    arm: str = arm("n2", ("n2", "n3"))
    payload: float = key(gt=0, default=0.25)  # kg at the end effector
    goals: int = key(ge=1, default=200)  # raw goal draws for the linear part
    episodes: int = key(ge=0, default=32)  # closed-loop episodes (0: skip)
    steps: int = key(ge=1, default=500)
    seed: int = key(ge=0, default=1000)
    threads: int = key(ge=1, default=1)
    # observer time constants T_o (s) to score (part 3; [] skips it)
    sweep_T: list[float] = key(gt=0, default=[])
    sweep_episodes: int = key(ge=1, default=200)
    out: Optional[str] = key(check=creatable, null="no file", default=None)
    overwrite: bool = key(default=False)


def main(argv=None) -> dict:
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("payload_stiffness.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    torch.set_num_threads(a.threads)
    t0 = time.perf_counter()
    res = {"n": a.n, "payload_kg": a.payload, "seed": a.seed,
           "linear": linear_part(a.n, a.payload, a.goals, a.seed)}
    if a.episodes > 0:
        res["closed_loop"] = closed_loop_part(a.n, a.payload, a.episodes, a.seed, a.steps)
    if a.sweep_T:
        Ts = [float(v) for v in a.sweep_T]
        res["sweep_T"] = sweep_part(a.n, a.payload, Ts, a.sweep_episodes, a.seed)
    res["wall_s"] = time.perf_counter() - t0
    res["command"] = "python scripts/experiments/payload_stiffness.py " + " ".join(argv)
    if a.out is not None:
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res))
    return res


if __name__ == "__main__":
    run_main(main)
