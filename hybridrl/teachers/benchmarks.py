"""The tracking benchmarks of the paper's RQ1-RQ4: its controllers by name and one
benchmark run of a controller on the plant (``closedloop.run_closed_loop``), as floats for the
tables.

* ``make_benchmark_controller(name, p_model, ...)``: "pid" | "lqr" | "lqr_decoupled" | "mpc".
* ``run_benchmark(controller, p_plant, benchmark)``: one rollout of a reference
  (``references.reference``) from rest at home -> RMS errors, torques, collisions, wall time.
"""

from __future__ import annotations

import torch

from ..plant.dynamics import split_state
from ..plant.params import ArmParams
from .closedloop import run_closed_loop, tracking_metrics

CONTROLLER_LABELS = {"pid": "PID (decoupled)", "lqr": "LQR", "lqr_decoupled": "LQR (decoupled gain)",
                     "mpc": "MPC"}


def mpc_available() -> bool:
    """True when ``hybridrl.teachers.mpc.TwoTimescaleMPC`` can be imported."""
    try:
        from .mpc import TwoTimescaleMPC  # noqa: F401
    except ImportError:
        return False
    return True


def make_benchmark_controller(name: str, p_model: ArmParams, estimator: bool = False,
                              hysteresis_comp: bool = False, pressure_loop: str | None = None):
    """Build a tracking benchmark's controller by name: "pid" | "lqr" | "lqr_decoupled" |
    "mpc": the paper's controllers as its RQ1-RQ4 compare them (the MPC without the goal
    teacher's disturbance observer and inertia scaling: ``goal_teacher.make_controller`` builds
    the teacher's own from its config).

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


make_controller = make_benchmark_controller  # the name the experiment scripts import
