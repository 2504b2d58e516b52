"""Time integration of the coupled model: ``step(p, x, u, dt)``.

Scheme (chosen by the convergence study in ``docs/model.md``, ``scripts/convergence_study.py``):
``p.substeps`` substeps of h = dt / substeps per call.  Each substep

1. q'' = M^-1 (tau_gen - b - F_elastic - B_damp q') with the rigid-body terms M and
   b = C q' + G refreshed every ``p.rigid_every`` substeps (multirate: the rigid chain's terms
   change on the slow time scale, the bellows' spring, gas and hysteresis forces on the fast
   one and are evaluated every substep); semi-implicit Euler: q' += h q'', q += h q';
2. the extension box: L is clipped to [L_min, L_max] and the velocity component into the wall
   is removed (a perfectly inelastic end stop, so the clip never adds energy);
3. eq. (4): the volume term exactly ((P + P_atm) V^kappa conserved), the valve flow by Euler;
4. eq. (3): the exact rate-independent Bouc-Wen update for the twist increment phi(L+) - phi(L).
"""

from __future__ import annotations

import torch

from . import chamber, kresling
from .dynamics import rigid_terms, split_input
from .params import ArmParams


def clip_box(p: ArmParams, L: torch.Tensor, Ld: torch.Tensor):
    """Clip L to [L_min, L_max] with the velocity into the stop removed.  -> (L, Ld)."""
    lo, hi = L < p.L_min, L > p.L_max
    L = L.clamp(p.L_min, p.L_max)
    Ld = torch.where(lo, Ld.clamp_min(0.0), torch.where(hi, Ld.clamp_max(0.0), Ld))
    return L, Ld


def _geometry(p: ArmParams, L: torch.Tensor):
    """phi(L) and dphi/dL(L) of eq. (1) sharing one evaluation of cos(delta + phi)."""
    c = 1 - (p.b_crease**2 - L * L) * (0.5 / p.R_plate**2)
    phi = torch.arccos(c.clamp(-1.0, 1.0)) - p.delta
    dphi = -L / (p.R_plate**2 * torch.sqrt((1 - c * c).clamp_min(1e-12)))
    return phi, dphi


def step(p: ArmParams, x: torch.Tensor, u: torch.Tensor, dt: float | None = None,
         substeps: int | None = None, rigid_every: int | None = None) -> torch.Tensor:
    """Advance the plant by ``dt`` (default p.dt = 5 ms) with the input held.

    x: [..., 6N], u: [..., 2N] -> x': [..., 6N].  The input is saturated as the actuators
    saturate (|tau| <= tau_max, |mdot| <= mdot_max, no venting below atmosphere).
    ``substeps``/``rigid_every`` override the parameter set's validated values (studies only).
    """
    dt = p.dt if dt is None else float(dt)
    k = p.substeps if substeps is None else int(substeps)
    every = p.rigid_every if rigid_every is None else int(rigid_every)
    h = dt / k
    n = p.n
    if x.shape[-1] != p.nx:
        raise ValueError(f"x has last dimension {x.shape[-1]}, expected 6N = {p.nx}")
    tau, mdot = split_input(p, u)
    tau = tau.clamp(-p.tau_max, p.tau_max)
    mdot = mdot.clamp(-p.mdot_max, p.mdot_max)
    s = x.unflatten(-1, (n, 6))
    th, thd, L, Ld, P, z = (s[..., i].contiguous() for i in range(6))
    d_th = torch.tensor(p.damp_theta, dtype=x.dtype, device=x.device)
    perm = [2 * i for i in range(n)] + [2 * i + 1 for i in range(n)]  # q order -> [theta, L]
    a_phi, a_z = p.alpha * p.K_phi, (1 - p.alpha) * p.K_phi
    from .kresling import phi_rest
    phi0 = phi_rest(p)
    phi, dphi = _geometry(p, L)
    Minv = b_th = b_L = None
    for j in range(k):
        if j % every == 0:
            q = torch.stack([th, L], -1).flatten(-2)
            qd = torch.stack([thd, Ld], -1).flatten(-2)
            M, b = rigid_terms(p, q, qd)
            Minv = torch.linalg.inv(M)[..., perm, :][..., :, perm]
            b = b[..., perm]
            b_th, b_L = b[..., :n], b[..., n:]
        F = (a_phi * (phi - phi0) + a_z * z) * dphi  # eq. (2) through dphi/dL
        rhs = torch.cat([tau - b_th - d_th * thd, p.area * P - b_L - F - p.damp_L * Ld], -1)
        acc = (Minv * rhs.unsqueeze(-2)).sum(-1)
        thd = thd + h * acc[..., :n]
        Ld = Ld + h * acc[..., n:]
        th = th + h * thd
        L_new, Ld = clip_box(p, L + h * Ld, Ld)
        phi_new, dphi = _geometry(p, L_new)
        P = chamber.pressure_update(p, P, L, L_new, chamber.effective_flow(p, P, mdot), h)
        z = kresling.bouc_wen_update(p, z, phi_new - phi)
        L, phi = L_new, phi_new
    return torch.stack([th, thd, L, Ld, P, z], -1).flatten(-2)
