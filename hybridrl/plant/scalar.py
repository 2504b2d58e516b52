"""One arm, one step, without torch: ``scalar_step(p)(x, u)`` for single-arm simulation and
the controllers' closed loops.

Same scheme, same arithmetic order and the same constants as ``integrate.step`` (20 substeps,
the rigid-body terms refreshed every 5, semi-implicit Euler, inelastic end-stop impulses,
eq. (4) volume term exact, eq. (3) exact Bouc-Wen update; see that module's docstring), in
float64 scalar code compiled by numba.  At batch 1 torch's per-op dispatch dominates the
torch step (about 6,900 ops per step: 130 steps/s eager, ~250 compiled, where inductor's
wrapper allocates ~500 tiny buffers per block); here one call is one native function.

The rigid-body terms are computed from the same bodies (``kinematics.bodies``) by a different
formulation than ``dynamics.rigid_terms_soa``: M = sum_k m_k Jv_k^T Jv_k + Jw_k^T I_k Jw_k over
the body Jacobians, b = C q' + G by a Newton-Euler pass (bias accelerations with q'' = 0,
gravity as an upward base acceleration, each body's force and moment projected on the joint
axes); ``tests/test_scalar_step.py`` checks both against the torch step in float64.

Shapes: x [6N], u [2N] (numpy or torch, any float dtype; a torch input gives a torch float64
output) -> x' [6N] float64.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - numba is a dependency; the message says what to do
    numba = None

from .kinematics import bodies
from .params import ArmParams

# indices into the scalar constant vector C
(_LMIN, _LMAX, _TAUMAX, _MDOTMAX, _B2, _KC, _KD, _DELTA, _PHI0, _APHI, _AZ, _AREA, _VDEAD,
 _PATM, _KAPPA, _DAMPL, _FLOWGAIN, _BETA, _G, _H, _LMAXIN, _LMININ, _BIG, _NSUB, _EVERY) = range(25)
STOP_ITERS = 3  # as integrate.STOP_ITERS
STOP_EPS = 1e-7  # as integrate.STOP_EPS


def _pack(p: ArmParams):
    """The constants of ``p`` as arrays: (C [25], damp_theta [N], pitch [N], link [N],
    mass [2N], com [2N, 3], inertia [2N, 3, 3])."""
    h = p.dt / p.substeps
    phi0 = math.acos(1 - (p.b_crease**2 - p.L_rest**2) / (2 * p.R_plate**2)) - p.delta
    C = np.zeros(25)
    C[[_LMIN, _LMAX, _TAUMAX, _MDOTMAX]] = p.L_min, p.L_max, p.tau_max, p.mdot_max
    C[[_B2, _KC, _KD, _DELTA, _PHI0]] = (p.b_crease**2, 0.5 / p.R_plate**2, -1.0 / p.R_plate**2,
                                         p.delta, phi0)
    C[[_APHI, _AZ, _AREA, _VDEAD, _PATM, _KAPPA, _DAMPL]] = (
        p.alpha * p.K_phi, (1 - p.alpha) * p.K_phi, p.area, p.V_dead, p.P_atm, p.kappa, p.damp_L)
    C[[_FLOWGAIN, _BETA, _G, _H]] = h * p.kappa * p.RgT, p.beta_bw, p.g, h
    C[[_LMAXIN, _LMININ, _BIG, _NSUB, _EVERY]] = (p.L_max - STOP_EPS, p.L_min + STOP_EPS, 1e20,
                                                  p.substeps, p.rigid_every)
    bs = bodies(p)
    mass = np.array([b.mass for b in bs])
    com = np.array([b.com for b in bs], dtype=np.float64)
    inertia = np.array([b.inertia for b in bs], dtype=np.float64).reshape(-1, 3, 3)
    pitch = np.array([1 if p.is_pitch(i) else 0 for i in range(p.n)], dtype=np.int64)
    link = np.array(p.link_lengths, dtype=np.float64)
    return (C, np.array(p.damp_theta, dtype=np.float64), pitch, link, mass, com, inertia)


# the kernels compile on their first call; cache=True keeps the machine code beside this module
# (numba's cache), so later processes load it instead of compiling again (~20 s)
_njit = numba.njit(cache=True) if numba is not None else (lambda f: f)


@_njit
def cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


# small products written out: numba sends ``@`` to BLAS, whose call costs more than a 3x3
@_njit
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@_njit
def mv3(A, v):
    return np.array([A[0, 0] * v[0] + A[0, 1] * v[1] + A[0, 2] * v[2],
                     A[1, 0] * v[0] + A[1, 1] * v[1] + A[1, 2] * v[2],
                     A[2, 0] * v[0] + A[2, 1] * v[1] + A[2, 2] * v[2]])


@_njit
def rot_inertia(R, I):
    """R I R^T for 3x3 R, I."""
    out = np.zeros((3, 3))
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for c in range(3):
                for d in range(3):
                    acc += R[a, c] * I[c, d] * R[b, d]
            out[a, b] = acc
    return out


@_njit
def matvec(A, v):
    n = v.shape[0]
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for j in range(n):
            acc += A[i, j] * v[j]
        out[i] = acc
    return out


@_njit
def rigid(th, L, thd, Ld, C, pitch, link, mass, com, inertia):
    """(M [2N, 2N], b [2N]) of eq. (5) in the split order [theta_1..N, L_1..N]."""
    n = th.shape[0]
    nb = 2 * n
    R = np.eye(3)
    o = np.zeros(3)
    w = np.zeros(3)
    al = np.zeros(3)
    a_o = np.array([0.0, 0.0, C[_G]])  # gravity as an upward base acceleration
    axes = np.zeros((n, 3))
    origins = np.zeros((n, 3))
    Zs = np.zeros((n, 3))
    cpos = np.zeros((nb, 3))
    F = np.zeros((nb, 3))
    Nm = np.zeros((nb, 3))
    Iw = np.zeros((nb, 3, 3))
    for i in range(n):
        c, s = math.cos(th[i]), math.sin(th[i])
        Rn = np.empty((3, 3))
        if pitch[i] == 1:  # rotation about the parent's y axis
            Rn[:, 0] = R[:, 0] * c - R[:, 2] * s
            Rn[:, 1] = R[:, 1]
            Rn[:, 2] = R[:, 0] * s + R[:, 2] * c
            axis = Rn[:, 1].copy()
        else:  # about the parent's z axis
            Rn[:, 0] = R[:, 0] * c + R[:, 1] * s
            Rn[:, 1] = R[:, 1] * c - R[:, 0] * s
            Rn[:, 2] = R[:, 2]
            axis = Rn[:, 2].copy()
        R = Rn
        Z = R[:, 2].copy()
        axes[i], origins[i], Zs[i] = axis, o, Z
        wj = axis * thd[i]
        al = al + cross(w, wj)
        w = w + wj
        D = L[i] + link[i]
        wZ = cross(w, Z)
        ww = cross(al, Z) + cross(w, wZ)
        a_p = a_o + ww * D + 2.0 * wZ * Ld[i]
        o_p = o + Z * D
        for j in range(2):
            k = 2 * i + j
            base = o if j == 0 else o_p
            acc0 = a_o if j == 0 else a_p
            r = mv3(R, com[k])
            cpos[k] = base + r
            acc = acc0 + cross(al, r) + cross(w, cross(w, r))
            F[k] = mass[k] * acc
            I = rot_inertia(R, inertia[k])
            Iw[k] = I
            Nm[k] = mv3(I, al) + cross(w, mv3(I, w))
        a_o = a_p
        o = o_p
    M = np.zeros((nb, nb))
    b = np.zeros(nb)
    # Jacobian columns of every body: theta_j moves bodies 2j.., L_j moves bodies 2j+1..
    Jv = np.zeros((nb, nb, 3))
    Jw = np.zeros((nb, nb, 3))
    for k in range(nb):
        seg = k // 2
        for j in range(n):
            if j <= seg:
                Jv[k, j] = cross(axes[j], cpos[k] - origins[j])
                Jw[k, j] = axes[j]
            if j < seg or (j == seg and k % 2 == 1):
                Jv[k, n + j] = Zs[j]
    for k in range(nb):
        for a in range(nb):
            b[a] += dot3(Jv[k, a], F[k]) + dot3(Jw[k, a], Nm[k])
            IJ = mv3(Iw[k], Jw[k, a])
            for c2 in range(a, nb):
                v = mass[k] * dot3(Jv[k, a], Jv[k, c2]) + dot3(Jw[k, c2], IJ)
                M[a, c2] += v
                if c2 != a:
                    M[c2, a] += v
    return M, b


@_njit
def gj_inverse(M):
    """Gauss-Jordan without pivoting, as integrate._inverse_spd (M SPD)."""
    n = M.shape[0]
    A = np.zeros((n, 2 * n))
    A[:, :n] = M
    for i in range(n):
        A[i, n + i] = 1.0
    for k in range(n):
        A[k] = A[k] / A[k, k]
        for i in range(n):
            if i != k:
                A[i] = A[i] - A[k] * A[i, k]
    return A[:, n:].copy()


@_njit
def gj_solve(G, r):
    n = G.shape[0]
    A = np.zeros((n, n + 1))
    A[:, :n] = G
    A[:, n] = r
    for k in range(n):
        A[k] = A[k] / A[k, k]
        for i in range(n):
            if i != k:
                A[i] = A[i] - A[k] * A[i, k]
    return A[:, n].copy()


@_njit
def stop_impulses(thd, Ld, v_lo, v_hi, Minv, n):
    """As integrate._stop_impulses: keep v_lo <= L' <= v_hi by inelastic impulses on the
    active bellows (W_AA mu = clamp(L') - L', q' += M^-1 E_A mu)."""
    act = np.zeros(n, dtype=np.bool_)
    for _ in range(STOP_ITERS):
        dv = np.minimum(np.maximum(Ld, v_lo), v_hi) - Ld
        anynew = False
        for i in range(n):
            if dv[i] != 0.0:
                act[i] = True
                anynew = True
        if not anynew:
            break
        a = act.astype(np.float64)
        G = np.zeros((n, n))
        for i in range(n):
            for j in range(n):
                G[i, j] = Minv[n + i, n + j] * a[i] * a[j]
            G[i, i] += 1.0 - a[i]
        mu = gj_solve(G, dv * a)
        for i in range(n):
            for j in range(n):
                thd[j] += Minv[n + i, j] * mu[i]
                Ld[j] += Minv[n + i, n + j] * mu[i]
    return thd, Ld


@_njit
def geometry(L, C):
    c = (L * L - C[_B2]) * C[_KC] + 1.0
    phi = np.arccos(np.minimum(np.maximum(c, -1.0), 1.0)) - C[_DELTA]
    dphi = L / np.sqrt(np.maximum(1.0 - c * c, 1e-12)) * C[_KD]
    return phi, dphi


@_njit
def bouc_wen(beta, z, dpsi):
    """Eq. (3), exact (as integrate._bouc_wen)."""
    out = np.empty_like(z)
    for i in range(z.shape[0]):
        s = math.copysign(1.0, dpsi[i])
        w = s * z[i]
        w_lin = w + dpsi[i] * s * (2.0 * beta)
        wp = max(w, 0.0)
        e = math.exp(wp - max(w_lin, 0.0))
        w_new = (1.0 - (1.0 - wp) * e) + min(w_lin, 0.0)
        out[i] = min(max(s * w_new, -1.0), 1.0)
    return out


@_njit
def step_kernel(x, u, C, d_th, pitch, link, mass, com, inertia):
    n = x.shape[0] // 6
    th, thd = x[0::6].copy(), x[1::6].copy()
    L, Ld = x[2::6].copy(), x[3::6].copy()
    P, z = x[4::6].copy(), x[5::6].copy()
    L = np.minimum(np.maximum(L, C[_LMIN]), C[_LMAX])
    tau = np.minimum(np.maximum(u[0::2], -C[_TAUMAX]), C[_TAUMAX])
    mdot = np.minimum(np.maximum(u[1::2], -C[_MDOTMAX]), C[_MDOTMAX])
    m_in, m_out = np.maximum(mdot, 0.0), np.minimum(mdot, 0.0)
    h = C[_H]
    inv_h = 1.0 / h
    phi, dphi = geometry(L, C)
    logV = np.log(C[_VDEAD] + L * C[_AREA])
    k, every = int(C[_NSUB]), int(C[_EVERY])
    Minv = np.zeros((2 * n, 2 * n))
    c_th = np.zeros(n)
    c_L = np.zeros(n)
    for j in range(k):
        if j % every == 0:
            M, b = rigid(th, L, thd, Ld, C, pitch, link, mass, com, inertia)
            Minv = gj_inverse(M)
            c_th = tau - b[:n]
            c_L = -b[n:]
        F = ((phi - C[_PHI0]) * C[_APHI] + z * C[_AZ]) * dphi  # eq. (2) through dphi/dL
        rhs = np.empty(2 * n)
        rhs[:n] = c_th - d_th * thd
        rhs[n:] = (c_L + P * C[_AREA]) - F - Ld * C[_DAMPL]
        acc = matvec(Minv, rhs)
        thd = thd + acc[:n] * h
        Ld = Ld + acc[n:] * h
        v_hi = (C[_LMAX] - L) * inv_h
        v_lo = (C[_LMIN] - L) * inv_h
        thd, Ld = stop_impulses(thd, Ld, v_lo, v_hi, Minv, n)
        th = th + thd * h
        Lp = L + Ld * h
        Lc = np.minimum(np.maximum(Lp, C[_LMIN]), C[_LMAX])
        sgn = np.sign(Lp - Lc)
        Ld = Ld - sgn * np.maximum(Ld * sgn, 0.0)
        phi_new, dphi = geometry(Lc, C)
        V_new = C[_VDEAD] + Lc * C[_AREA]  # eq. (4): volume term exactly, valve flow by Euler
        logV_new = np.log(V_new)
        Pabs = (P + C[_PATM]) * np.exp((logV - logV_new) * C[_KAPPA])
        flow = m_in + m_out * np.maximum(np.sign(P), 0.0)
        P = np.maximum(Pabs + flow / V_new * C[_FLOWGAIN], 0.0) - C[_PATM]
        z = bouc_wen(C[_BETA], z, phi_new - phi)
        L, phi, logV = Lc, phi_new, logV_new
    v_hi = np.maximum(C[_LMAXIN] - L, 0.0) * C[_BIG]
    v_lo = np.minimum(C[_LMININ] - L, 0.0) * C[_BIG]
    thd, Ld = stop_impulses(thd, Ld, v_lo, v_hi, Minv, n)
    out = np.empty(6 * n)
    out[0::6], out[1::6], out[2::6], out[3::6], out[4::6], out[5::6] = th, thd, L, Ld, P, z
    return out


def _get_kernels():
    if numba is None:
        raise ImportError("hybridrl.plant.scalar needs numba (pip install numba)")
    return step_kernel, rigid


class ScalarStep:
    """``step(p, x, u)`` for one arm (default dt, substeps, rigid_every) in compiled scalar
    code.  x: [6N], u: [2N] (numpy or torch) -> x' [6N] float64 (torch in, torch out)."""

    def __init__(self, p: ArmParams):
        self.p = p
        self._consts = _pack(p)
        self._step, self._rigid = _get_kernels()

    def __call__(self, x, u):
        p = self.p
        is_torch = hasattr(x, "detach")
        xa = np.ascontiguousarray((x.detach().cpu().numpy() if is_torch else np.asarray(x)),
                                  dtype=np.float64)
        ua = np.ascontiguousarray((u.detach().cpu().numpy() if hasattr(u, "detach")
                                   else np.asarray(u)), dtype=np.float64)
        if xa.shape != (p.nx,) or ua.shape != (p.nq,):
            raise ValueError(f"scalar_step takes one arm: x [{p.nx}], u [{p.nq}]; got "
                             f"{xa.shape}, {ua.shape} (batches: integrate.step)")
        out = self._step(xa, ua, *self._consts)
        if is_torch:
            import torch
            return torch.from_numpy(out)
        return out

    def rigid_terms(self, q, qd):
        """(M [2N, 2N], b [2N]) in q order [theta_1, L_1, ...] (for the tests)."""
        q, qd = np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64)
        M, b = self._rigid(q[0::2].copy(), q[1::2].copy(), qd[0::2].copy(), qd[1::2].copy(),
                           self._consts[0], *self._consts[2:])
        n = self.p.n
        order = np.empty(2 * n, dtype=np.int64)  # q index -> split index
        order[0::2], order[1::2] = np.arange(n), n + np.arange(n)
        return M[np.ix_(order, order)], b[order]


@lru_cache(maxsize=32)
def scalar_step(p: ArmParams) -> ScalarStep:
    """The ``ScalarStep`` of ``p`` (one per parameter set)."""
    return ScalarStep(p)
