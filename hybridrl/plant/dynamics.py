"""Multibody dynamics of the chain (eq. 5) and the coupled state derivative.

    M(q) q'' + C(q, q') q' + G(q) + F_elastic(q, z) + B_damp q' = tau_gen,   tau_gen = [tau_i, A P_i]

M, C and G are computed from body Jacobians of the rigid chain ``kinematics.bodies(p)``:

    M = sum_b m_b Jv_b^T Jv_b + Jw_b^T I_b Jw_b
    C = sum_b m_b Jv_b^T dJv_b + Jw_b^T (I_b dJw_b + [w_b]x I_b Jw_b)      (M' - 2C is skew)
    G = sum_b m_b g Jv_b[z, :]

State x: [..., 6N], per segment [theta, theta', L, L', P, z]; input u: [..., 2N], per segment
[tau, mdot].  Everything is batched and follows the dtype/device of its inputs.
"""

from __future__ import annotations

import torch

from . import chamber, kresling
from .kinematics import (_body_tensors, body_poses, joint_axes, joint_origins, mm3, mv3,
                         point_jacobian)
from .params import ArmParams


# ---------------------------------------------------------------------------------------------
# state layout helpers
# ---------------------------------------------------------------------------------------------
def split_state(p: ArmParams, x: torch.Tensor):
    """x: [..., 6N] -> (q [..., 2N], qd [..., 2N], P [..., N], z [..., N])."""
    if x.shape[-1] != p.nx:
        raise ValueError(f"x has last dimension {x.shape[-1]}, expected 6N = {p.nx}")
    s = x.unflatten(-1, (p.n, 6))
    q = torch.stack([s[..., 0], s[..., 2]], -1).flatten(-2)
    qd = torch.stack([s[..., 1], s[..., 3]], -1).flatten(-2)
    return q, qd, s[..., 4], s[..., 5]


def join_state(p: ArmParams, q, qd, P, z) -> torch.Tensor:
    """Inverse of ``split_state``."""
    qs, qds = q.unflatten(-1, (p.n, 2)), qd.unflatten(-1, (p.n, 2))
    s = torch.stack([qs[..., 0], qds[..., 0], qs[..., 1], qds[..., 1], P, z], -1)
    return s.flatten(-2)


def split_input(p: ArmParams, u: torch.Tensor):
    """u: [..., 2N] -> (tau [..., N], mdot [..., N])."""
    if u.shape[-1] != p.nq:
        raise ValueError(f"u has last dimension {u.shape[-1]}, expected 2N = {p.nq}")
    return u[..., 0::2], u[..., 1::2]


# ---------------------------------------------------------------------------------------------
# rigid-body terms
# ---------------------------------------------------------------------------------------------
def _kin(p: ArmParams, q: torch.Tensor):
    c, Rb, R, o_rev, _ = body_poses(p, q)
    mass, _, I_loc, anc, rev, before = _body_tensors(p, q.dtype, str(q.device))
    axes = joint_axes(p, R)
    orig = joint_origins(p, R, o_rev)
    Jv = point_jacobian(rev, anc, axes, orig, c)  # [..., nb, nj, 3]
    Jw = axes.unsqueeze(-3) * (anc * rev).unsqueeze(-1)  # [..., nb, nj, 3]
    Iw = Rb @ I_loc @ Rb.transpose(-1, -2)  # [..., nb, 3, 3]
    return dict(c=c, axes=axes, orig=orig, Jv=Jv, Jw=Jw, Iw=Iw, mass=mass, anc=anc, rev=rev,
                before=before)


def _mass(k) -> torch.Tensor:
    Jv, Jw, Iw, m = k["Jv"], k["Jw"], k["Iw"], k["mass"]
    M = torch.einsum("...bji,...bki->...jk", Jv * m.view(-1, 1, 1), Jv)
    return M + torch.einsum("...bji,...bil,...bkl->...jk", Jw, Iw, Jw)


def _gravity(p: ArmParams, k) -> torch.Tensor:
    return p.g * torch.einsum("...bj,b->...j", k["Jv"][..., 2], k["mass"])


def _jacobian_rates(k, qd):
    """Time derivatives of the body Jacobians and the body velocities."""
    axes, orig, c, rev, anc, before = k["axes"], k["orig"], k["c"], k["rev"], k["anc"], k["before"]
    w_par = torch.einsum("kj,...ji,...j->...ki", before * rev, axes, qd)  # frame before joint k
    adot = torch.linalg.cross(w_par, axes, dim=-1)  # [..., nj, 3]
    J_o = point_jacobian(rev, before, axes, orig, orig)  # [..., nj, nj, 3]
    v_o = torch.einsum("...kji,...j->...ki", J_o, qd)  # joint-origin velocities
    v_c = torch.einsum("...bji,...j->...bi", k["Jv"], qd)
    w_b = torch.einsum("...bji,...j->...bi", k["Jw"], qd)
    r = c.unsqueeze(-2) - orig.unsqueeze(-3)
    dr = v_c.unsqueeze(-2) - v_o.unsqueeze(-3)
    ad, a = adot.unsqueeze(-3).expand_as(r), axes.unsqueeze(-3).expand_as(r)
    dJr = torch.linalg.cross(ad, r, dim=-1) + torch.linalg.cross(a, dr, dim=-1)
    dJv = torch.where(rev.view(-1, 1) > 0, dJr, ad) * anc.unsqueeze(-1)
    dJw = ad * (anc * rev).unsqueeze(-1)
    return dJv, dJw, w_b


def _coriolis_matrix(k, qd) -> torch.Tensor:
    dJv, dJw, w_b = _jacobian_rates(k, qd)
    Jv, Jw, Iw, m = k["Jv"], k["Jw"], k["Iw"], k["mass"]
    C = torch.einsum("...bji,...bki->...jk", Jv * m.view(-1, 1, 1), dJv)
    IJw = torch.einsum("...bil,...bkl->...bki", Iw, Jw)  # I_b Jw_b (columns k)
    wxIJw = torch.linalg.cross(w_b.unsqueeze(-2).expand_as(IJw), IJw, dim=-1)
    IdJw = torch.einsum("...bil,...bkl->...bki", Iw, dJw)
    return C + torch.einsum("...bji,...bki->...jk", Jw, IdJw + wxIJw)


def mass_matrix(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """M(q) of eq. (5).  q: [..., 2N] -> [..., 2N, 2N] (kg, kg m, kg m^2 blocks)."""
    return _mass(_kin(p, q))


def gravity(p: ArmParams, q: torch.Tensor) -> torch.Tensor:
    """G(q) = dU_g/dq of eq. (5).  q: [..., 2N] -> [..., 2N] (N m on theta, N on L)."""
    return _gravity(p, _kin(p, q))


def coriolis_matrix(p: ArmParams, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """C(q, q') of eq. (5), the factorisation with M' - 2C skew.  -> [..., 2N, 2N]."""
    return _coriolis_matrix(_kin(p, q), qd)


def coriolis(p: ArmParams, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """The vector C(q, q') q'.  q, qd: [..., 2N] -> [..., 2N]."""
    return (coriolis_matrix(p, q, qd) @ qd.unsqueeze(-1)).squeeze(-1)


def elastic_force(p: ArmParams, q: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """F_elastic(q, z) of eq. (5): zero on theta, crease force (eq. 2 through dphi/dL) on L."""
    F = torch.zeros_like(q)
    F[..., 1::2] = kresling.crease_force(p, q[..., 1::2], z)
    return F


def damping_vector(p: ArmParams, dtype, device) -> torch.Tensor:
    """Diagonal of B_damp in q order: [2N]."""
    d = []
    for i in range(p.n):
        d += [p.damp_theta[i], p.damp_L]
    return torch.tensor(d, dtype=dtype, device=device)


def generalized_force(p: ArmParams, tau: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """tau_gen = [tau_i, A P_i] in q order, with tau saturated at +-tau_max."""
    return torch.stack([tau.clamp(-p.tau_max, p.tau_max), p.area * P], -1).flatten(-2)


def acceleration(p: ArmParams, q, qd, P, z, tau) -> torch.Tensor:
    """q'' from eq. (5).  q, qd: [..., 2N]; P, z, tau: [..., N] -> [..., 2N]."""
    k = _kin(p, q)
    M = _mass(k)
    Cqd = (_coriolis_matrix(k, qd) @ qd.unsqueeze(-1)).squeeze(-1)
    rhs = (generalized_force(p, tau, P) - Cqd - _gravity(p, k) - elastic_force(p, q, z)
           - damping_vector(p, q.dtype, q.device) * qd)
    return torch.linalg.solve(M, rhs.unsqueeze(-1)).squeeze(-1)


def derivative(p: ArmParams, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Continuous-time coupled model x' = f(x, u): eq. (5), eq. (4) and eq. (3).

    x: [..., 6N], u: [..., 2N] -> [..., 6N].  Inputs saturate (|tau| <= tau_max,
    |mdot| <= mdot_max, no venting below atmosphere) as the actuators do.
    """
    q, qd, P, z = split_state(p, x)
    tau, mdot = split_input(p, u)
    qdd = acceleration(p, q, qd, P, z, tau)
    L, Ld = q[..., 1::2], qd[..., 1::2]
    Pd = chamber.pressure_rate(p, L, Ld, P, chamber.effective_flow(p, P, mdot))
    zd = kresling.bouc_wen_rate(p, L, Ld, z)
    return join_state(p, qd, qdd, Pd, zd)


def energy(p: ArmParams, x: torch.Tensor) -> torch.Tensor:
    """Total energy (J): kinetic + gravitational + crease elastic (incl. the Bouc-Wen store) + gas.

    x: [..., 6N] -> [...].  Conserved by the conservative model (no damping, alpha = 1, valves
    shut); never increased by the full model with the valves shut.
    """
    q, qd, P, z = split_state(p, x)
    k = _kin(p, q)
    M = _mass(k)
    T = 0.5 * (qd.unsqueeze(-2) @ M @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    Ug = p.g * (k["c"][..., 2] * k["mass"]).sum(-1)
    L = q[..., 1::2]
    phi = kresling.phi_of_length(p, L)
    Ue = (0.5 * p.alpha * p.K_phi * (phi - kresling.phi_rest(p)) ** 2
          + kresling.hysteretic_energy(p, z)).sum(-1)
    Eg = chamber.gas_energy(p, L, P).sum(-1)
    return T + Ug + Ue + Eg


# ---------------------------------------------------------------------------------------------
# fast path for the integrator: M(q) and the bias C(q, q') q' + G(q) in one pass
# ---------------------------------------------------------------------------------------------
def rigid_terms(p: ArmParams, q: torch.Tensor, qd: torch.Tensor):
    """(M [..., 2N, 2N], b = C q' + G [..., 2N]) with the bias from a Newton-Euler recursion.

    An independent formulation of the same terms as ``mass_matrix``/``coriolis``/``gravity``:
    body bias accelerations are propagated down the chain (q'' = 0, gravity as an upward base
    acceleration, the recursive Newton-Euler trick) and projected with the body Jacobians,
    b = sum_b Jv_b^T m_b (a_b + g e_z) + Jw_b^T (I_b alpha_b + w_b x I_b w_b).  Used on the hot
    path because it builds no Jacobian time derivative; the tests check it against the others.
    """
    c, Rb, R, o_rev, o_plate = body_poses(p, q)
    mass, _, I_loc, anc, rev, _ = _body_tensors(p, q.dtype, str(q.device))
    axes = joint_axes(p, R)
    orig = joint_origins(p, R, o_rev)
    Jv = point_jacobian(rev, anc, axes, orig, c)  # [..., nb, nj, 3]
    Jw = axes.unsqueeze(-3) * (anc * rev).unsqueeze(-1)
    Iw = mm3(mm3(Rb, I_loc), Rb.transpose(-1, -2))
    nb, nj = Jv.shape[-3], Jv.shape[-2]
    batch = q.shape[:-1]
    Jv_f = Jv.transpose(-1, -2)  # [..., nb, 3, nj]
    Jw_f = Jw.transpose(-1, -2)
    sm = mass.sqrt().view(-1, 1, 1)
    A = (Jv_f * sm).reshape(*batch, nb * 3, nj)
    IJw = mm3(Iw, Jw_f).reshape(*batch, nb * 3, nj)
    Jw_r = Jw_f.reshape(*batch, nb * 3, nj)
    M = A.transpose(-1, -2) @ A + Jw_r.transpose(-1, -2) @ IJw  # bmm: 18x6 blocks
    # forward recursion of bias accelerations (world frame)
    cross = torch.linalg.cross
    w = torch.zeros(*batch, 3, dtype=q.dtype, device=q.device)
    al = torch.zeros_like(w)
    a_o = torch.zeros_like(w)
    a_o[..., 2] = p.g  # gravity as base acceleration
    thd, Ld = qd[..., 0::2], qd[..., 1::2]
    acc, ws, als = [], [], []
    for i in range(p.n):
        ai = axes[..., 2 * i, :]
        ei = R[..., i, :, 2]
        wj = ai * thd[..., i:i + 1]
        al = al + cross(w, wj, dim=-1)
        w = w + wj
        r = c[..., 2 * i, :] - o_rev[..., i, :]
        acc.append(a_o + cross(al, r, dim=-1) + cross(w, cross(w, r, dim=-1), dim=-1))
        rp = o_plate[..., i, :] - o_rev[..., i, :]
        a_o = (a_o + cross(al, rp, dim=-1) + cross(w, cross(w, rp, dim=-1), dim=-1)
               + 2 * cross(w, ei * Ld[..., i:i + 1], dim=-1))
        r2 = c[..., 2 * i + 1, :] - o_plate[..., i, :]
        acc.append(a_o + cross(al, r2, dim=-1) + cross(w, cross(w, r2, dim=-1), dim=-1))
        ws += [w, w]
        als += [al, al]
    acc = torch.stack(acc, -2)  # [..., nb, 3]
    wb = torch.stack(ws, -2)
    alb = torch.stack(als, -2)
    f = acc * mass.view(-1, 1)
    Iwb = mv3(Iw, wb)
    n_ = mv3(Iw, alb) + cross(wb, Iwb, dim=-1)
    b = (mv3(Jv_f.reshape(*batch, nb * 3, nj).transpose(-1, -2), f.reshape(*batch, nb * 3))
         + mv3(Jw_r.transpose(-1, -2), n_.reshape(*batch, nb * 3)))
    return M, b
