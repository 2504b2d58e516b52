"""Multibody dynamics of the chain (eq. 5) and the coupled state derivative.

    M(q) q'' + C(q, q') q' + G(q) + F_elastic(q, z) + B_damp q' = tau_gen,   tau_gen = [tau_i, A P_i]

M, C and G are computed from body Jacobians of the rigid chain ``kinematics.bodies(p)``:

    M = sum_b m_b Jv_b^T Jv_b + Jw_b^T I_b Jw_b
    C = sum_b m_b Jv_b^T dJv_b + Jw_b^T (I_b dJw_b + [w_b]x I_b Jw_b)      (M' - 2C is skew)
    G = sum_b m_b g Jv_b[z, :]

State x: [..., 6N], per segment [theta, theta', L, L', P, z]; input u: [..., 2N], per segment
[tau, mdot].  Everything is batched and follows the dtype/device of its inputs.  ``split_state``
and ``gravity`` also take one state or configuration as a list of Python floats (the
controllers' batch-1 path; ``gravity`` then runs the chain recursion ``_gravity_floats``).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

from . import chamber, kresling
from .kinematics import (_body_tensors, bodies, body_poses, joint_axes, joint_origins,
                         point_jacobian)
from .params import ArmParams


# ---------------------------------------------------------------------------------------------
# state layout helpers
# ---------------------------------------------------------------------------------------------
def split_state(p: ArmParams, x: torch.Tensor):
    """x: [..., 6N] -> (q [..., 2N], qd [..., 2N], P [..., N], z [..., N]); a list of 6N floats
    gives lists."""
    if isinstance(x, list):
        q, qd = [0.0] * p.nq, [0.0] * p.nq
        q[0::2], q[1::2], qd[0::2], qd[1::2] = x[0::6], x[2::6], x[1::6], x[3::6]
        return q, qd, x[4::6], x[5::6]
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
    """G(q) = dU_g/dq of eq. (5).  q: [..., 2N] -> [..., 2N] (N m on theta, N on L).

    A list of 2N floats gives a list, by the chain recursion ``_gravity_floats``.
    """
    if isinstance(q, list):
        return _gravity_floats(p, q)
    return _gravity(p, _kin(p, q))


@lru_cache(maxsize=64)
def _gravity_chain(p: ArmParams) -> tuple:
    """Per segment for ``_gravity_floats``: (pitch, l_i, housing and plate as (m_b, COM in the
    body frame), m_2i, m_2i+1), where m_j is the mass that joint j (q order) moves, that of
    the bodies j, j+1, ..., 2N-1 (kg)."""
    segs = _chain_constants(p)
    m = [sg[key]["m"] for sg in segs for key in ("h", "p")]
    return tuple((sg["pitch"], sg["l"], (sg["h"]["m"], sg["h"]["com"]),
                  (sg["p"]["m"], sg["p"]["com"]), sum(m[2 * i:]), sum(m[2 * i + 1:]))
                 for i, sg in enumerate(segs))


def _lin(u, a, v, b):
    """a u + b v for 3-vectors u, v (tuples of floats)."""
    return (a * u[0] + b * v[0], a * u[1] + b * v[1], a * u[2] + b * v[2])


def _gravity_floats(p: ArmParams, q: list) -> list:
    """G(q) of eq. (5) for one configuration q (2N floats): U_g = g sum_b m_b c_b,z
    differentiated joint by joint.  Joint j moves the bodies j, j+1, ... (mass m_j, first moment
    h_j = sum m_b c_b); a revolute joint turns them about the line (o_rev_i, a_i), a prismatic
    one shifts them along Z_i:

        G_theta_i = g [a_i x (h_2i - m_2i o_rev_i)]_z,     G_L_i = g m_2i+1 Z_i,z.

    Frames (the columns X, Y, Z of R_i, ``kinematics.segment_frames``) by one pass up the
    chain, h by one pass down it.  The same G as ``_gravity`` on the body Jacobians to
    round-off (tests).
    """
    X, Y, Z = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
    o = (0.0, 0.0, 0.0)  # o_rev_i, the base for i = 0
    chain = _gravity_chain(p)
    frames = []
    for i, (pitch, l, (m_h, com_h), (m_p, com_p), _, _) in enumerate(chain):
        c, s = math.cos(q[2 * i]), math.sin(q[2 * i])
        if pitch:  # R_i = R_i-1 Rot(y, theta_i)
            X, Z = _lin(X, c, Z, -s), _lin(X, s, Z, c)
            a = Y
        else:  # R_i = R_i-1 Rot(z, theta_i)
            X, Y = _lin(X, c, Y, s), _lin(Y, c, X, -s)
            a = Z
        o_plate = _lin(o, 1.0, Z, l + q[2 * i + 1])
        c_h, c_p = (_lin(_lin(origin, 1.0, X, com[0]), 1.0, _lin(Y, com[1], Z, com[2]), 1.0)
                    for origin, com in ((o, com_h), (o_plate, com_p)))  # COMs o + R com
        frames.append((a, Z, o, m_h, c_h, m_p, c_p))
        o = o_plate
    G = [0.0] * p.nq
    h = (0.0, 0.0, 0.0)
    for i in reversed(range(p.n)):
        (a, Z, o, m_h, c_h, m_p, c_p), (m_rev, m_pri) = frames[i], chain[i][4:]
        h = _lin(h, 1.0, c_p, m_p)
        G[2 * i + 1] = p.g * m_pri * Z[2]
        h = _lin(h, 1.0, c_h, m_h)
        r = _lin(h, 1.0, o, -m_rev)
        G[2 * i] = p.g * (a[0] * r[1] - a[1] * r[0])
    return G


def coriolis_matrix(p: ArmParams, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """C(q, q') of eq. (5), the factorisation with M' - 2C skew.  -> [..., 2N, 2N]."""
    if qd.shape[-1] != p.nq:
        raise ValueError(f"qd has last dimension {qd.shape[-1]}, expected 2N = {p.nq}")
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
# Layout: "structure of arrays" with the batch LAST, e.g. a world vector is [3, B] and the joint
# angles are [N, B].  On the CPU every torch op costs a few microseconds of dispatch, and
# reductions over a small last dimension or products of tiny matrices are slow; with the batch
# last every op is a contiguous elementwise op or a reduction over a short leading axis.

@lru_cache(maxsize=64)
def _chain_constants(p: ArmParams):
    """Per-segment rigid-body constants for ``rigid_terms_soa`` (python floats).

    Each body's rotational inertia about its COM is written as I = lam E + sum_r mu_r v_r v_r^T
    (eigen-decomposition of the body-frame inertia around its most repeated eigenvalue), so that
    in world axes I_w = lam E + sum_r mu_r g_r g_r^T with g_r = R v_r: no 3x3 products.
    """
    bs = bodies(p)
    segs = []
    for i in range(p.n):
        seg = {"l": p.link_lengths[i], "pitch": p.is_pitch(i)}
        for key, b in (("h", bs[2 * i]), ("p", bs[2 * i + 1])):
            inertia = np.array(b.inertia, dtype=np.float64).reshape(3, 3)
            ev, vec = np.linalg.eigh(inertia)
            scale = max(abs(ev).max(), 1e-300)
            # the most repeated eigenvalue (a body symmetric about its axis has two equal ones)
            groups = [[k for k in range(3) if abs(ev[k] - ev[j]) <= 1e-12 * scale] for j in range(3)]
            base = max(groups, key=len)
            lam = float(ev[base].mean())
            terms = []
            for k in range(3):
                if k in base:
                    continue
                v = vec[:, k]
                v = v / np.linalg.norm(v)
                v = [0.0 if abs(c) < 1e-14 else float(c) for c in v]
                terms.append((float(ev[k] - lam), tuple(v)))
            com = tuple(float(c) for c in b.com)
            seg[key] = {"m": float(b.mass), "com": com, "lam": lam, "terms": terms,
                        "axial": com[0] == 0.0 and com[1] == 0.0}
        segs.append(seg)
    return segs


_SCALARS: dict = {}


def _sc(v: float, like: torch.Tensor) -> torch.Tensor:
    """A cached 0-dim tensor holding ``v`` in the dtype/device of ``like``.

    On the CPU, ``tensor * 2.0`` wraps and converts the Python number on every call (about
    10 us at batch 1, several times the op itself); a 0-dim tensor operand skips that.
    """
    key = (float(v), like.dtype, like.device)
    t = _SCALARS.get(key)
    if t is None:
        t = _SCALARS[key] = torch.tensor(float(v), dtype=like.dtype, device=like.device)
    return t


def _ext(v: torch.Tensor) -> torch.Tensor:
    """[3, B] -> [5, B] (x, y, z, x, y): cyclic shifts become views (see ``_cross``)."""
    return torch.cat([v, v[:2]])


def _cross(a5: torch.Tensor, b5: torch.Tensor) -> torch.Tensor:
    """a x b for world vectors in ``_ext`` form ([5, B]) -> [3, B]."""
    return a5[1:4] * b5[2:5] - a5[2:5] * b5[1:4]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product of [3, B] vectors -> [B]."""
    return (a * b).sum(0)


def _local(X, Y, Z, v):
    """World vector R v of a body-frame constant v (3 floats) with R = [X Y Z]."""
    out = None
    for col, c in zip((X, Y, Z), v):
        if c != 0.0:
            out = col * _sc(c, col) if out is None else torch.add(out, col, alpha=c)
    return out


@lru_cache(maxsize=16)
def _eye3(dtype, device):
    return torch.eye(3, dtype=dtype, device=device)


def rigid_terms_soa(p: ArmParams, theta: torch.Tensor, L: torch.Tensor, theta_d: torch.Tensor,
                    L_d: torch.Tensor, order: str = "q", segs=None):
    """M(q) and the bias b = C(q, q') q' + G(q) of eq. (5), batch-last ("structure of arrays").

    theta, L, theta_d, L_d: [N, B] -> (M [2N, 2N, B], b [2N, B]).  ``order="q"`` gives the rows
    in q order [theta_1, L_1, ...]; ``order="split"`` in the order [theta_1..theta_N, L_1..L_N].

    Same quantities as ``mass_matrix`` + ``coriolis`` + ``gravity`` (to round-off), computed by
    recursions over the chain on [3, B] world vectors instead of [B, nb, nj, 3] Jacobians:

    * M by the composite-rigid-body algorithm: column k is the spatial force I_k^c S_k of the
      subtree of joint k (composite mass, first moment h and inertia about the world origin)
      dotted with the motion axes S_j = (a_j, o_j x a_j) (revolute) or (0, e_j) (prismatic);
    * b by the recursive Newton-Euler algorithm with q'' = 0 and gravity as an upward base
      acceleration: body bias accelerations forward, forces and moments backward.
    """
    n = p.n
    # segs may be given: ``torch.compile`` cannot trace the eigendecomposition in
    # ``_chain_constants``, so the compiled plant step passes it in
    segs = _chain_constants(p) if segs is None else segs
    dt, dev = theta.dtype, theta.device
    if theta.shape[0] != n:
        raise ValueError(f"theta has leading dimension {theta.shape[0]}, expected N = {n}")
    Bshape = theta.shape[1:]
    eye = (torch.eye(3, dtype=dt, device=dev) if torch.compiler.is_compiling()
           else _eye3(dt, dev)).view(3, 3, *([1] * len(Bshape)))
    Xp, Yp, Zp = eye[:, 0], eye[:, 1], eye[:, 2]
    cth, sth = torch.cos(theta), torch.sin(theta)
    g = p.g
    # ---- forward pass: frames, velocities, bias accelerations ---------------------------------
    o = None  # joint origin o_rev_i (None: world origin)
    w = al = None  # angular velocity / acceleration of the current segment (None: zero)
    a_o = None  # bias acceleration of o_rev_i, gravity as +g e_z at the base
    fr = []
    for i in range(n):
        sg = segs[i]
        c, s = cth[i], sth[i]
        if sg["pitch"]:
            X, Y, Z = Xp * c - Zp * s, Yp, Xp * s + Zp * c
            axis = Y
        else:
            X, Y, Z = Xp * c + Yp * s, Yp * c - Xp * s, Zp
            axis = Z
        if i == 0:  # the base frame's constant columns broadcast: give them the batch shape
            X, Y, Z = (t.expand(3, *Bshape) for t in (X, Y, Z))
            axis = Y if sg["pitch"] else Z
        D = L[i] + _sc(sg["l"], L)
        o_plate = Z * D if o is None else o + Z * D
        Z5 = _ext(Z)
        # velocities (revolute joint: w += a theta'; alpha += w_parent x a theta')
        wj = axis * theta_d[i]
        if w is None:
            w, al = wj, torch.zeros_like(wj)
        else:
            al = al + _cross(_ext(w), _ext(wj))
            w = w + wj
        w5 = _ext(w)
        u = _cross(w5, Z5)  # w x Z
        ww = _cross(_ext(al), Z5) + _cross(w5, _ext(u))  # alpha x Z + w x (w x Z)
        if a_o is None:
            a_o = (Zp * _sc(g, Zp)).expand(3, *Bshape)
        a_p = torch.addcmul(a_o + ww * D, u, L_d[i], value=2.0)  # plate origin; Coriolis 2 w x Z L'

        bodies_i = []
        for key, base_acc, origin in (("h", a_o, o), ("p", a_p, o_plate)):
            bd = sg[key]
            if bd["axial"]:
                cz = bd["com"][2]
                r = Z * _sc(cz, Z) if cz != 0.0 else None
                acc = torch.add(base_acc, ww, alpha=cz) if cz != 0.0 else base_acc
            else:
                r = _local(X, Y, Z, bd["com"])
                r5 = _ext(r)
                acc = (base_acc + _cross(_ext(al), r5)
                       + _cross(w5, _ext(_cross(w5, r5))))
            if r is None:
                cpos = origin if origin is not None else torch.zeros_like(Z)
            else:
                cpos = r if origin is None else origin + r
            bodies_i.append((bd, acc, cpos, r))
        # moments about the COMs (n = I alpha + w x I w), both bodies of the segment together
        n_seg = al * _sc(segs[i]["h"]["lam"] + segs[i]["p"]["lam"], al)
        gterms = {}
        for key in ("h", "p"):
            for mu, v in sg[key]["terms"]:
                gterms[v] = gterms.get(v, 0.0) + mu
        gvec = {}
        for v, mu in gterms.items():
            if mu == 0.0:
                continue
            gv = Z if v == (0.0, 0.0, 1.0) else _local(X, Y, Z, v)
            wxg = u if v == (0.0, 0.0, 1.0) else _cross(w5, _ext(gv))
            gvec[v] = gv
            n_seg = torch.add(n_seg, gv * _dot(gv, al) + wxg * _dot(gv, w), alpha=mu)
        fr.append(dict(X=X, Y=Y, Z=Z, axis=axis, o=o, o_plate=o_plate, D=D, Z5=Z5,
                       bodies=bodies_i, n_seg=n_seg, gvec=gvec))
        a_o = a_p
        o = o_plate
        Xp, Yp, Zp = X, Y, Z
    # ---- backward pass: bias forces; composite inertias for M -------------------------------
    zero3 = torch.zeros(3, *Bshape, dtype=dt, device=dev)
    F = None  # force transmitted through joint (segment i+1 subtree), world
    Nm = None  # moment about o_rev_{i+1}
    b_th, b_L = [None] * n, [None] * n
    # composites: mass (float), first moment h [3, B], scalar part s [B] and matrix part Q [3, 3, B]
    mc, hc, sc, Qc = 0.0, None, None, None
    comp = [None] * (2 * n)  # per joint in q order: (m, h, s, Q)
    for i in reversed(range(n)):
        f = fr[i]
        Z, D, Z5 = f["Z"], f["D"], f["Z5"]
        (bh, acc_h, c_h, r_h), (bp, acc_p, c_p, r_p) = f["bodies"]
        f_h, f_p = acc_h * _sc(bh["m"], acc_h), acc_p * _sc(bp["m"], acc_p)
        F_plate = f_p if F is None else F + f_p
        b_L[i] = _dot(Z, F_plate)
        # moment about o_rev_i: n_seg + r_h x f_h + (D Z + r_p) x f_p + D Z x F_next + N_next
        zacc = f_p * D if F is None else (F + f_p) * D
        extra = None
        for bd, r, fb in ((bh, r_h, f_h), (bp, r_p, f_p)):
            if r is None:
                continue
            if bd["axial"]:
                zacc = torch.add(zacc, fb, alpha=bd["com"][2])
            else:
                t = _cross(_ext(r), _ext(fb))
                extra = t if extra is None else extra + t
        Nrev = f["n_seg"] + _cross(Z5, _ext(zacc))
        if extra is not None:
            Nrev = Nrev + extra
        if Nm is not None:
            Nrev = Nrev + Nm
        b_th[i] = _dot(f["axis"], Nrev)
        F = F_plate + f_h
        Nm = Nrev
        # composite inertia: plate body then housing body
        for j, (bd, cpos, key) in ((2 * i + 1, (bp, c_p, "p")), (2 * i, (bh, c_h, "h"))):
            m = bd["m"]
            mc += m
            hc = cpos * _sc(m, cpos) if hc is None else torch.add(hc, cpos, alpha=m)
            sb = torch.add(_sc(bd["lam"], cpos), _dot(cpos, cpos), alpha=m)
            sc = sb if sc is None else sc + sb
            Qb = (cpos.unsqueeze(1) * cpos.unsqueeze(0)) * _sc(-m, cpos)
            for mu, v in bd["terms"]:
                gv = f["gvec"].get(v)
                if gv is None:
                    gv = Z if v == (0.0, 0.0, 1.0) else _local(f["X"], f["Y"], Z, v)
                Qb = torch.addcmul(Qb, gv.unsqueeze(1), gv.unsqueeze(0), value=mu)
            Qc = Qb if Qc is None else Qc + Qb
            comp[j] = (mc, hc, sc, Qc)
    # ---- M: spatial force of each subtree dotted with the motion axes -------------------------
    S, Fk = [], []
    for i in range(n):
        f = fr[i]
        a = f["axis"]
        o_i = f["o"]
        v = _cross(_ext(o_i), _ext(a)) if o_i is not None else zero3
        S.append(torch.cat([a, v]))
        S.append(torch.cat([zero3, f["Z"]]))
        m, h, s, Q = comp[2 * i]
        h5 = _ext(h)
        Ia = a * s + (Q * a.unsqueeze(0)).sum(1)
        Nk = Ia + _cross(h5, _ext(v)) if o_i is not None else Ia
        pk = torch.add(_cross(_ext(a), h5), v, alpha=m)
        Fk.append(torch.cat([Nk, pk]))
        m, h, s, Q = comp[2 * i + 1]
        Fk.append(torch.cat([_cross(_ext(h), f["Z5"]), f["Z"] * _sc(m, h)]))
    nq = 2 * n
    Sst = torch.stack(S)  # [2N, 6, B]
    cols = [(Sst[:k + 1] * Fk[k].unsqueeze(0)).sum(1) for k in range(nq)]  # M_jk, j <= k
    order_q = list(range(nq)) if order == "q" else [2 * i for i in range(n)] + [2 * i + 1 for i in range(n)]
    entries = [cols[max(j, k)][min(j, k)] for j in order_q for k in order_q]
    M = torch.stack(entries).view(nq, nq, *Bshape)
    b = torch.stack([(b_th if j % 2 == 0 else b_L)[j // 2] for j in order_q])
    return M, b


def rigid_terms(p: ArmParams, q: torch.Tensor, qd: torch.Tensor):
    """(M [..., 2N, 2N], b = C q' + G [..., 2N]) of eq. (5) in one pass.  q, qd: [..., 2N].

    Composite-rigid-body M and recursive Newton-Euler bias (``rigid_terms_soa``): an
    independent formulation of the same terms as ``mass_matrix``/``coriolis``/``gravity``; the
    tests check it against them and against Pinocchio.
    """
    if q.shape[-1] != p.nq or qd.shape[-1] != p.nq:
        raise ValueError(f"q, qd have last dimensions {q.shape[-1]}, {qd.shape[-1]}, "
                         f"expected 2N = {p.nq}")
    batch = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1])
    qf = q.expand(*batch, p.nq).reshape(-1, p.nq).t()
    qdf = qd.expand(*batch, p.nq).reshape(-1, p.nq).t()
    M, b = rigid_terms_soa(p, qf[0::2].contiguous(), qf[1::2].contiguous(),
                           qdf[0::2].contiguous(), qdf[1::2].contiguous())
    M = M.permute(2, 0, 1).reshape(*batch, p.nq, p.nq)
    b = b.t().reshape(*batch, p.nq)
    return M, b
