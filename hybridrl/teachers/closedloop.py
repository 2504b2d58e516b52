"""Closed-loop runner: any ``Controller`` on the plant for a fixed number of 5 ms steps.

``run_closed_loop(controller, p_plant, x0, targets, steps)`` steps ``plant.step`` with the
controller's raw input.  With an ideal pressure loop (``pressure_loop_ideal=True`` or the
controller's ``pressure_loop.ideal``) the plant's P is set to the controller's ``last_P_cmd``
before each step (the IdealLoop contract of ``pressure.py``).  The plant parameters may differ
from the controller's model (perturbations).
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
CONTROLLER_LABELS = {"pid": "PID (decoupled)", "lqr": "LQR", "lqr_decoupled": "LQR (decoupled gain)",
                     "mpc": "MPC"}


def mpc_available() -> bool:
    """True when ``hybridrl.teachers.mpc.TwoTimescaleMPC`` can be imported."""
    try:
        from .mpc import TwoTimescaleMPC  # noqa: F401
    except ImportError:
        return False
    return True


def make_controller(name: str, p_model: ArmParams, estimator: bool = False,
                    hysteresis_comp: bool = False, pressure_loop: str | None = None):
    """Build a controller by name: "pid" | "lqr" | "lqr_decoupled" | "mpc".

    pressure_loop: "modeled" | "naive_pi" | "ideal" or None for each controller's default (PID:
    naive PI; LQR and MPC: modeled).  estimator/hysteresis_comp switch the shared estimator and
    the Bouc-Wen compensation.  Raises ImportError for "mpc" when the MPC module is missing.
    """
    from .estimator import DisturbanceEstimator
    from .lqr import LQR
    from .pid import DecoupledPID
    from .pressure import make_pressure_loop
    if name not in CONTROLLER_LABELS:
        raise ValueError(f"unknown controller {name!r}; allowed: {sorted(CONTROLLER_LABELS)}")
    if name == "pid":
        return DecoupledPID(p_model, pressure_loop=pressure_loop, estimator=estimator,
                            hysteresis_comp=hysteresis_comp)
    if name in ("lqr", "lqr_decoupled"):
        return LQR(p_model, pressure_loop=pressure_loop or "modeled", estimator=estimator,
                   hysteresis_comp=hysteresis_comp, decoupled=name == "lqr_decoupled")
    from .mpc import TwoTimescaleMPC
    return TwoTimescaleMPC(p_model, pressure_loop=make_pressure_loop(pressure_loop or "modeled"),
                           estimator=DisturbanceEstimator(p_model) if estimator else None,
                           hysteresis_comp=hysteresis_comp)


def run_benchmark(controller, p_plant: ArmParams, benchmark: str, steps: int | None = None,
                  progress=None, x0: torch.Tensor | None = None, final_steps: int = 100) -> dict:
    """One rollout of a tracking benchmark from the plant's rest at home; floats for tables.

    Returns rms_theta [N] (rad), rms_L_mm [N], rms_tau [N] and rms_tau_worst (N m), rms_P_err_kPa
    [N] (when the controller commands pressure), worst_theta (rad), final_theta [N] (rad, mean
    |theta - theta_d| over the last ``final_steps`` = 100 steps, 0.5 s, of the final hold),
    colliding_steps, solver_failures, steps, wall_s.
    """
    import time

    from ..plant.linearize import equilibrium_state
    from .references import home, reference
    q_d = reference(p_plant, benchmark)
    T = q_d.shape[0] if steps is None else min(int(steps), q_d.shape[0])
    if x0 is None:
        x0, _ = equilibrium_state(p_plant, home(p_plant).unsqueeze(0))
    t0 = time.perf_counter()
    out = run_closed_loop(controller, p_plant, x0, q_d, T, progress=progress)
    wall = time.perf_counter() - t0
    m = tracking_metrics(p_plant, out)
    kf = min(int(final_steps), T)
    res = {"rms_theta": m["rms_theta"][0].tolist(), "rms_L_mm": (1e3 * m["rms_L"][0]).tolist(),
           "rms_tau": m["rms_tau"][0].tolist(), "rms_tau_worst": float(m["rms_tau_worst"][0]),
           "worst_theta": float(m["rms_theta"][0].max()),
           "final_theta": (split_state(p_plant, out["x"][-kf:])[0][:, 0, 0::2]
                           - out["target"][-kf:, 0, 0::2]).abs().mean(0).tolist(),
           "colliding_steps": int(m["colliding_steps"][0]),
           "solver_failures": out["solver_failures"] if not torch.is_tensor(out["solver_failures"])
           else int(out["solver_failures"].sum()), "steps": T, "wall_s": round(wall, 2)}
    if "rms_P_err" in m:
        res["rms_P_err_kPa"] = (1e-3 * m["rms_P_err"][0]).tolist()
    return res


def write_markdown_section(path, key: str, text: str, title: str | None = None) -> None:
    """Replace (or append) the block between ``<!-- key:begin -->`` and ``<!-- key:end -->``."""
    import os
    begin, end = f"<!-- {key}:begin -->", f"<!-- {key}:end -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = open(path).read() if os.path.exists(path) else (f"# {title}\n\n" if title else "")
    if begin in old and end in old:
        a, b = old.index(begin), old.index(end) + len(end)
        new = old[:a] + block.rstrip("\n") + old[b:]
    else:
        new = old.rstrip("\n") + ("\n\n" if old.strip() else "") + block
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(new)
