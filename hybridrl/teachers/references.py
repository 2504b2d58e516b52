"""The two joint-space tracking benchmarks of the paper's "Problem Setting".

Both start at the home configuration q_0 = [0, L_rest] per segment (L_rest = 60 mm), at rest at
its holding pressures, and are sampled at the 5 ms control step.  Each leg is a linear ramp from
the previous waypoint to the next one followed by a hold; q_d(t): [T, 2N] in q order.

**single_target** (2.5 s, T = 500): one leg, a 1.0 s ramp to

    theta = [+0.60, +0.50, -0.50] rad,  L = [66, 64, 62] mm

then a 1.5 s hold.  Every DOF moves at once, the yaw joints in opposite directions, the pitch
joint loads itself with gravity (its holding torque goes from -0.04 to -0.44 N m), and the
lengths stay in the part of the box where the single-acting bellows can hold them.

**five_leg** (7.5 s, T = 1500): five legs of 1.0 s ramp + 0.5 s hold through

    leg 1  theta = [+0.80, +0.90, -0.60]   L = [68, 66, 64] mm
    leg 2  theta = [-0.80, -0.90, +0.60]   L = [62, 70, 60] mm   (sign reversal of every joint)
    leg 3  theta = [+1.20, +1.70, -1.00]   L = [72, 64, 66] mm   (pitch near its limit)
    leg 4  theta = [-1.20, -1.70, +1.00]   L = [61, 73, 62] mm   (full-range reversal, lengths near
                                                                  the holdable ends)
    leg 5  back home                        L = [60, 60, 60] mm

Feasibility box (checked by ``check_feasible`` and tests): pitch joints within their touching
angle less the 0.10 rad MPC margin (touching angle 1.855 rad at N = 3, so |theta_2| <= 1.755), yaw
joints within [-pi, pi], lengths inside [L_min, L_max] = [54, 79] mm and, beyond the paper's box,
inside [60, 73] mm where the nominal holding pressure P_0 lies within [0, P_max] (below about
58 mm the crease spring pushes the bellows out and a single-acting bellows cannot pull; above
about 76 mm the stroke-end hardening needs more than 50 kPa).  No waypoint or ramp point
collides (``collision_report``).  For N != 3 the per-segment pattern is cycled (segment i takes
the values of segment i mod 3, pitch values on pitch joints only, clipped to their limits).
"""

from __future__ import annotations

import math

import torch

from ..plant.kinematics import collision_report, joint_limits
from ..plant.linearize import holding_inputs
from ..plant.params import ArmParams
from .ik import home  # noqa: F401  (q_0 [2N], the references' start; ik.home)

DT = 0.005
MARGIN = 0.10  # rad, the MPC's touching-angle margin

SINGLE_TARGET = {"ramp_s": 1.0, "hold_s": 1.5,
                 "legs": [((0.60, 0.50, -0.50), (0.066, 0.064, 0.062))]}
FIVE_LEG = {"ramp_s": 1.0, "hold_s": 0.5,
            "legs": [((0.80, 0.90, -0.60), (0.068, 0.066, 0.064)),
                     ((-0.80, -0.90, 0.60), (0.062, 0.070, 0.060)),
                     ((1.20, 1.70, -1.00), (0.072, 0.064, 0.066)),
                     ((-1.20, -1.70, 1.00), (0.061, 0.073, 0.062)),
                     ((0.0, 0.0, 0.0), (0.060, 0.060, 0.060))]}
BENCHMARKS = {"single_target": SINGLE_TARGET, "five_leg": FIVE_LEG}


def _waypoint(p: ArmParams, theta3, L3) -> list:
    lo, hi = joint_limits(p, margin=MARGIN)
    q = []
    for i in range(p.n):
        th = theta3[i % 3]
        if p.n != 3 and not p.is_pitch(i) and (i % 3) == 1:
            th = 0.5 * th  # a yaw joint taking a pitch slot moves less (N != 3 only)
        q += [min(max(th, lo[i]), hi[i]), L3[i % 3]]
    return q


def waypoints(p: ArmParams, name: str) -> torch.Tensor:
    """The benchmark's waypoints [legs, 2N] (after the home start)."""
    spec = _spec(name)
    return torch.tensor([_waypoint(p, th, L) for th, L in spec["legs"]], dtype=torch.float64)


def _spec(name: str) -> dict:
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; allowed: {sorted(BENCHMARKS)}")
    return BENCHMARKS[name]


def reference(p: ArmParams, name: str, dt: float = DT, dtype=torch.float64) -> torch.Tensor:
    """q_d [T, 2N] of benchmark ``name`` ("single_target" | "five_leg") at step ``dt``."""
    spec = _spec(name)
    n_ramp, n_hold = round(spec["ramp_s"] / dt), round(spec["hold_s"] / dt)
    prev = home(p)
    out = []
    for w in waypoints(p, name):
        s = torch.arange(1, n_ramp + 1, dtype=torch.float64) / n_ramp
        out.append(prev + s.unsqueeze(-1) * (w - prev))
        out.append(w.expand(n_hold, -1))
        prev = w
    return torch.cat(out).to(dtype)


def check_feasible(p: ArmParams, q_d: torch.Tensor) -> dict:
    """Feasibility report of a reference q_d [T, 2N]: limits, holding pressures, collisions."""
    lo, hi = joint_limits(p, margin=MARGIN)
    th, L = q_d[:, 0::2], q_d[:, 1::2]
    in_joint = bool(((th >= torch.tensor(lo, dtype=q_d.dtype) - 1e-12)
                     & (th <= torch.tensor(hi, dtype=q_d.dtype) + 1e-12)).all())
    in_box = bool(((L >= p.L_min) & (L <= p.L_max)).all())
    _, P0 = holding_inputs(p, q_d.double())
    adj, non = collision_report(p, q_d)
    return {"joint_limits": in_joint, "length_box": in_box,
            "P0_min": float(P0.min()), "P0_max": float(P0.max()),
            "holdable": bool((P0 >= 0).all() and (P0 <= p.P_max).all()),
            "colliding_points": int((adj | non).sum()), "T": q_d.shape[0],
            "duration_s": q_d.shape[0] * DT, "pitch_limit": min(hi[i] for i in range(p.n)
                                                                if p.is_pitch(i)) if p.n > 1
            else math.inf}
