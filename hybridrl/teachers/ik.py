"""Inverse kinematics and goal canonicalization (paper, "Canonicalization makes labels a
function" and "The Teacher's Ceiling at Three Segments").

The MPC conditions on a joint-space target q_goal while the student sees only p_goal; with
2N - 3 redundant DOF a goal has many postures.  Canonicalization makes q_goal a *function* of
p_goal: a deterministic resolved-rate (damped least-squares) IK started from home, with the
joint-limit-centering term disabled, projected onto the MPC's feasibility box, run from a
fixed ordered list of base-yaw starts.  Two rules choose among the converged candidates:

* ``canonicalize_first`` (the N = 2 rule): the first converged candidate;
* ``canonicalize_pressure_aware``: candidates from the base-yaw starts x ascending extension
  caps (73 to 78.5 mm) in a fixed order; the first whose holding pressure stays below
  ``p_low`` (30 kPa), else the converged one with the lowest holding pressure, else reject.

Everything is batched over goals and runs in float64; the same goal gives the same posture
whatever the batch it is solved in (no randomness, per-goal independent iterations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import torch

from ..plant.kinematics import ee_jacobian, forward_kinematics, joint_limits
from ..plant.linearize import holding_inputs
from ..plant.params import ArmParams


@dataclass(frozen=True)
class IKConfig:
    """Settings of the resolved-rate IK and the canonicalization rules (SI units)."""

    tol: float = 1e-3  # m, converged when |p_ee - p_goal| < tol
    iters: int = 250  # fixed number of DLS iterations (deterministic)
    damping: float = 0.02  # m, DLS damping lambda in (J J^T + lambda^2 I)^-1
    max_dtheta: float = 0.15  # rad, per-iteration step clip on joint angles
    max_dL: float = 0.004  # m, per-iteration step clip on lengths
    margin: float = 0.10  # rad, joint limits at the touching angle less this margin (MPC's box)
    hold_frac: float = 0.8  # feasibility: holding inputs within this fraction of the limits
    yaw_starts: tuple = (0.0, 2 * math.pi / 5, -2 * math.pi / 5, 4 * math.pi / 5,
                         -4 * math.pi / 5)  # rad, base-yaw starts in their fixed order
    caps: tuple = (0.073, 0.075, 0.077, 0.0785)  # m, ascending extension caps (pressure-aware)
    p_low: float = 30e3  # Pa, pressure-aware rule's preferred holding-pressure bound
    # m, the first rule's best-residual admission: with no candidate converged (residual < tol),
    # the lowest-residual candidate is admitted if its residual is below accept_tol; 0 = off
    # (the paper's rule: reject).  Raw goals near the extension box's top lie up to about 3 mm
    # outside the box the IK is confined to (docs/model.md, "best-residual admission")
    accept_tol: float = 0.0

    def __post_init__(self):
        if not (math.isfinite(self.accept_tol) and self.accept_tol >= 0):
            raise ValueError(f"accept_tol={self.accept_tol!r} must be finite and >= 0 (m; 0 is "
                             f"off)")


def home(p: ArmParams, dtype=torch.float64) -> torch.Tensor:
    """Home configuration q = [0, L_rest, ...]: [2N]."""
    return torch.tensor([0.0, p.L_rest] * p.n, dtype=dtype)


@lru_cache(maxsize=64)
def holdable_ceiling(p: ArmParams, frac: float = 0.8) -> tuple:
    """Longest extension of each bellows holdable within ``frac`` of P_max (m), per segment.

    Evaluated at home (the chain straight up, the other bellows at rest), where each bellows
    carries its full distal weight; bisection on the holding pressure of eq. (5) at rest, which
    rises monotonically with L (crease spring with stroke-end hardening).  -> tuple of N floats.
    """
    out = []
    for i in range(p.n):
        lo, hi = p.L_rest, p.L_max
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            q = home(p)
            q[2 * i + 1] = mid
            P0 = holding_inputs(p, q)[1][i].item()
            lo, hi = (mid, hi) if P0 <= frac * p.P_max else (lo, mid)
        out.append(lo)
    return tuple(out)


def feasibility_box(p: ArmParams, cfg: IKConfig = IKConfig(), cap: float | None = None):
    """The MPC's feasibility box for IK: (lo [2N], hi [2N]) in q order.

    Joint angles within the touching angles less ``cfg.margin`` (yaw joints in [-pi, pi]);
    lengths between rest and the longest extension holdable within ``cfg.hold_frac`` of the
    pressure limit (``holdable_ceiling``), or, when ``cap`` is given (the pressure-aware rule's
    extension caps), between rest and min(cap, L_max); the holdability of a capped posture is
    checked on its holding pressures (``holding_feasible``).
    """
    jlo, jhi = joint_limits(p, margin=cfg.margin)
    if cap is None:
        tops = holdable_ceiling(p, cfg.hold_frac)
    else:
        tops = (min(cap, p.L_max),) * p.n
    if min(tops) <= p.L_rest:
        raise ValueError(f"extension cap {min(tops)} m must exceed L_rest = {p.L_rest} m")
    lo, hi = [], []
    for i in range(p.n):
        lo += [jlo[i], p.L_rest]
        hi += [jhi[i], tops[i]]
    return torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)


def holding_pressure(p: ArmParams, q: torch.Tensor):
    """Holding inputs of posture q: (tau_0 [..., N] N m, P_0 [..., N] Pa)."""
    return holding_inputs(p, q)


def holding_feasible(p: ArmParams, q: torch.Tensor, frac: float = 0.8) -> torch.Tensor:
    """Posture holdable within ``frac`` of the actuator limits: |tau_0| <= frac tau_max and
    0 <= P_0 <= frac P_max for every segment.  q: [..., 2N] -> [...] bool."""
    tau0, P0 = holding_pressure(p, q)
    return ((tau0.abs() <= frac * p.tau_max).all(-1) & (P0 >= 0).all(-1)
            & (P0 <= frac * p.P_max).all(-1))


def solve_ik(p: ArmParams, p_goal: torch.Tensor, q0: torch.Tensor, lo: torch.Tensor,
             hi: torch.Tensor, cfg: IKConfig = IKConfig()):
    """Projected damped-least-squares IK.

    p_goal: [..., 3], q0: [..., 2N] (broadcast together), lo/hi: [2N] or broadcastable.
    Returns (q [..., 2N], err [...] in m, converged [...] bool).  No joint-limit-centering term:
    the only secondary effect is the projection onto the box, where a coordinate at a bound
    whose step points outward is removed from the Jacobian for that iteration.
    """
    shape = torch.broadcast_shapes(p_goal.shape[:-1], q0.shape[:-1])
    g = p_goal.to(torch.float64).expand(*shape, 3)
    q = q0.to(torch.float64).expand(*shape, p.nq).clone()
    lo = lo.to(torch.float64)
    hi = hi.to(torch.float64)
    q = torch.maximum(torch.minimum(q, hi), lo)
    clip = torch.tensor([cfg.max_dtheta, cfg.max_dL] * p.n, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    lam2 = cfg.damping**2
    for _ in range(cfg.iters):
        e = g - forward_kinematics(p, q)
        J = ee_jacobian(p, q)  # [..., 3, 2N]
        for _pass in range(2):
            dq = (J.transpose(-1, -2) @ torch.linalg.solve(
                J @ J.transpose(-1, -2) + lam2 * eye, e.unsqueeze(-1))).squeeze(-1)
            blocked = ((q <= lo) & (dq < 0)) | ((q >= hi) & (dq > 0))
            J = J * (~blocked).unsqueeze(-2)
        dq = torch.maximum(torch.minimum(dq, clip), -clip)
        q = torch.maximum(torch.minimum(q + dq, hi), lo)
    err = (g - forward_kinematics(p, q)).norm(dim=-1)
    return q, err, err < cfg.tol


def yaw_start_configs(p: ArmParams, cfg: IKConfig = IKConfig()) -> torch.Tensor:
    """The ordered IK starts: home with the base yaw set to each of ``cfg.yaw_starts``: [S, 2N]."""
    q = home(p).repeat(len(cfg.yaw_starts), 1)
    q[:, 0] = torch.tensor(cfg.yaw_starts, dtype=torch.float64)
    return q


@dataclass
class Canonical:
    """Result of a canonicalization over G goals."""

    q: torch.Tensor  # [G, 2N] canonical posture (undefined where not ok)
    ok: torch.Tensor  # [G] bool, a converged candidate exists
    err: torch.Tensor  # [G] m, IK residual of the chosen candidate
    P0: torch.Tensor  # [G, N] Pa, holding pressures of the chosen posture
    tau0: torch.Tensor  # [G, N] N m, holding torques of the chosen posture
    candidate: torch.Tensor  # [G] long, index of the chosen candidate in the fixed order (-1)


def _pick(p: ArmParams, q, err, conv, choose):
    tau0, P0 = holding_pressure(p, q)  # [G, C, N]
    idx = choose(conv, P0, tau0)  # [G]
    ok = idx >= 0
    safe = idx.clamp_min(0)
    take = lambda t: t.gather(1, safe.view(-1, *([1] * (t.dim() - 1))).expand(-1, 1, *t.shape[2:])).squeeze(1)
    return Canonical(q=take(q), ok=ok, err=take(err), P0=take(P0), tau0=take(tau0),
                     candidate=torch.where(ok, idx, torch.full_like(idx, -1)))


def _first_true(mask: torch.Tensor) -> torch.Tensor:
    """Index of the first True along dim 1, -1 if none.  mask: [G, C] -> [G]."""
    C = mask.shape[1]
    ar = torch.arange(C, device=mask.device).expand_as(mask)
    idx = torch.where(mask, ar, torch.full_like(ar, C)).min(1).values
    return torch.where(idx < C, idx, torch.full_like(idx, -1))


def canonicalize_first(p: ArmParams, p_goal: torch.Tensor, cfg: IKConfig = IKConfig(),
                       starts: torch.Tensor | None = None) -> Canonical:
    """The N = 2 rule: the first converged candidate over the ordered starts.

    p_goal: [G, 3].  At N = 2 the default starts are home only; at N >= 3 the base-yaw starts.
    Lengths are bounded by the box of ``feasibility_box`` (rest to L_max) and the chosen posture
    is reported with its holding inputs (the narrow task admits it only if holdable).  With
    ``cfg.accept_tol`` > 0 a goal no candidate converged on takes its lowest-residual candidate
    (the first of equal ones) if that residual is below ``accept_tol`` (best-residual admission:
    the posture in the box nearest the goal; ``Canonical.err`` reports its residual).
    """
    if starts is None:
        starts = home(p).unsqueeze(0) if p.n <= 2 else yaw_start_configs(p, cfg)
    lo, hi = feasibility_box(p, cfg)
    G = p_goal.shape[0]
    q, err, conv = solve_ik(p, p_goal.unsqueeze(1), starts.unsqueeze(0).expand(G, -1, -1), lo, hi, cfg)

    def choose(c, P0, tau0):
        first = _first_true(c)
        if not cfg.accept_tol > 0:
            return first
        best = err.argmin(1)  # the first of equal residuals
        near = err.gather(1, best.unsqueeze(1)).squeeze(1) < cfg.accept_tol
        return torch.where(first >= 0, first, torch.where(near, best, torch.full_like(best, -1)))

    return _pick(p, q, err, conv, choose)


def pressure_aware_candidates(p: ArmParams, p_goal: torch.Tensor, cfg: IKConfig = IKConfig()):
    """All candidates in their fixed order: caps ascending (outer) x base-yaw starts (inner).

    Returns (q [G, C, 2N], err [G, C], converged [G, C]) with C = len(caps) * len(yaw_starts).
    """
    starts = yaw_start_configs(p, cfg)
    qs, errs, convs = [], [], []
    for cap in cfg.caps:
        lo, hi = feasibility_box(p, cfg, cap=cap)
        q, err, conv = solve_ik(p, p_goal.unsqueeze(1),
                                starts.unsqueeze(0).expand(p_goal.shape[0], -1, -1), lo, hi, cfg)
        qs.append(q)
        errs.append(err)
        convs.append(conv)
    return torch.cat(qs, 1), torch.cat(errs, 1), torch.cat(convs, 1)


def canonicalize_pressure_aware(p: ArmParams, p_goal: torch.Tensor,
                                cfg: IKConfig = IKConfig()) -> Canonical:
    """The pressure-aware rule: first candidate holding below ``cfg.p_low`` (max over bellows,
    with 0 <= P_0 and |tau_0| within ``hold_frac`` tau_max), else the lowest-pressure converged
    candidate, else reject.  p_goal: [G, 3]."""
    q, err, conv = pressure_aware_candidates(p, p_goal, cfg)

    def choose(c, P0, tau0):
        Pm = P0.max(-1).values
        torque_ok = (tau0.abs() <= cfg.hold_frac * p.tau_max).all(-1)
        good = c & torque_ok & (P0.min(-1).values >= 0) & (Pm < cfg.p_low)
        first = _first_true(good)
        Pmask = torch.where(c, Pm, torch.full_like(Pm, math.inf))
        low = Pmask.argmin(1)
        low = torch.where(c.any(1), low, torch.full_like(low, -1))
        return torch.where(first >= 0, first, low)

    return _pick(p, q, err, conv, choose)
