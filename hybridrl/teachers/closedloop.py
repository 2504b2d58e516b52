"""Closed-loop runner: any ``Controller`` on the plant for a fixed number of 5 ms steps.

``run_closed_loop(controller, p_plant, x0, targets, steps)`` steps ``plant.step`` with the
controller's raw input.  With an ideal pressure loop (``pressure_loop_ideal=True`` or the
controller's ``pressure_loop.ideal``) the plant's P is set to the controller's ``last_P_cmd``
before each step (the IdealLoop contract of ``pressure.py``).  The plant parameters may differ
from the controller's model (perturbations).  ``tracking_metrics`` turns a run into RMS
errors.  The tracking benchmarks built on it (the paper's controllers by name, one benchmark
run) are ``benchmarks``; the goal teacher's controller is ``goal_teacher.make_controller``.
"""

from __future__ import annotations

from typing import Callable

import torch

from ..plant.dynamics import join_state, split_state
from ..plant.integrate import step
from ..plant.kinematics import collision_report
from ..plant.params import ArmParams


def run_closed_loop(controller, p_plant: ArmParams, x0: torch.Tensor,
                    targets: torch.Tensor | Callable, steps: int,
                    pressure_loop_ideal: bool = False, progress=None) -> dict:
    """Run ``steps`` steps.  x0: [B, 6N]; targets: [T >= steps, B, 2N] (or [T, 2N], broadcast)
    or a callable k -> [B, 2N] (k the step index).

    Returns a dict of tensors: ``x`` [T+1, B, 6N], ``u`` [T, B, 2N], ``target`` [T, B, 2N],
    ``P_cmd`` and ``tau`` [T, B, N] when the controller exposes ``last_P_cmd``/``last_tau``,
    ``colliding_steps`` [B] (steps after which ``collision_report`` flags an adjacent or
    non-adjacent contact), ``solver_failures`` (the controller's ``solver_failures`` if it
    counts them, else None).  ``progress``: optional callable invoked once per step.
    """
    if x0.dim() != 2 or x0.shape[-1] != p_plant.nx:
        raise ValueError(f"x0 must be [B, {p_plant.nx}], got {tuple(x0.shape)}")
    B = x0.shape[0]
    if callable(targets):
        target_at = targets
    else:
        if targets.shape[0] < steps:
            raise ValueError(f"targets has {targets.shape[0]} steps, need at least steps={steps}")
        tg = targets if targets.dim() == 3 else targets.unsqueeze(1).expand(-1, B, -1)
        target_at = lambda k: tg[k]  # noqa: E731
    ideal = pressure_loop_ideal or bool(getattr(getattr(controller, "pressure_loop", None),
                                                "ideal", False))
    controller.reset(B)
    x = x0
    xs, us, tgs, Pc, ta = [x0], [], [], [], []
    coll = torch.zeros(B, dtype=torch.long, device=x0.device)
    for k in range(steps):
        t = target_at(k).to(dtype=x.dtype, device=x.device).expand(B, -1)
        u = controller.act(x, t)
        P_cmd = getattr(controller, "last_P_cmd", None)
        if ideal:
            if P_cmd is None:
                raise ValueError("an ideal pressure loop needs a controller exposing last_P_cmd")
            q, qd, _, z = split_state(p_plant, x)
            x = join_state(p_plant, q, qd, P_cmd.to(x.dtype).clamp(0.0, p_plant.P_max), z)
        x = step(p_plant, x, u)
        adj, non = collision_report(p_plant, split_state(p_plant, x)[0])
        coll += (adj | non).long()
        xs.append(x)
        us.append(u)
        tgs.append(t)
        if P_cmd is not None:
            Pc.append(P_cmd.clone())
        tau = getattr(controller, "last_tau", None)
        if tau is not None:
            ta.append(tau.clone())
        if progress is not None:
            progress()
    out = {"x": torch.stack(xs), "u": torch.stack(us), "target": torch.stack(tgs),
           "colliding_steps": coll,
           "solver_failures": _solver_failures(controller)}
    if len(Pc) == steps:
        out["P_cmd"] = torch.stack(Pc)
    if len(ta) == steps:
        out["tau"] = torch.stack(ta)
    return out


def _solver_failures(controller):
    """The controller's failed-solve count (``solver_failures`` or ``n_failures``), else None."""
    for name in ("solver_failures", "n_failures"):
        v = getattr(controller, name, None)
        if v is not None:
            return int(v) if not torch.is_tensor(v) else v
    return None


def tracking_metrics(p: ArmParams, out: dict, skip: int = 0) -> dict:
    """Per-joint RMS errors and the worst joint's RMS torque of a ``run_closed_loop`` result.

    Errors use the state after each step against that step's target: e_k = q_{k+1} - q_d,k.
    Returns tensors over the batch: ``rms_theta`` [B, N] (rad), ``rms_L`` [B, N] (m),
    ``rms_tau`` [B, N] (N m, applied torque after saturation), ``rms_tau_worst`` [B],
    ``rms_P_err`` [B, N] (Pa, P - P_cmd, where P_cmd exists), ``colliding_steps`` [B].
    """
    q = split_state(p, out["x"][1:])[0][skip:]
    tg = out["target"][skip:]
    e = q - tg
    tau = out["u"][skip:, :, 0::2].clamp(-p.tau_max, p.tau_max)
    rms_tau = tau.pow(2).mean(0).sqrt()
    res = {"rms_theta": e[..., 0::2].pow(2).mean(0).sqrt(),
           "rms_L": e[..., 1::2].pow(2).mean(0).sqrt(),
           "rms_tau": rms_tau, "rms_tau_worst": rms_tau.max(-1).values,
           "colliding_steps": out["colliding_steps"]}
    if "P_cmd" in out:
        P = split_state(p, out["x"][1:])[2][skip:]
        res["rms_P_err"] = (P - out["P_cmd"][skip:]).pow(2).mean(0).sqrt()
    return res


# ---------------------------------------------------------------------------------------------
# experiment helpers (used by scripts/experiments/rq*.py)
# ---------------------------------------------------------------------------------------------
