"""One arm, one step, without torch: ``scalar_step(p)(x, u)`` for single-arm simulation and
the controllers' closed loops.

Same scheme, same arithmetic order and the same constants as ``integrate.step`` (20 substeps,
the rigid-body terms refreshed every 5, semi-implicit Euler, inelastic end-stop impulses,
eq. (4) volume term exact, eq. (3) exact Bouc-Wen update; see that module's docstring), in
float64 scalar code compiled by numba.  At batch 1 torch's per-op dispatch dominates the
torch step (about 6,900 ops per step: 130 steps/s eager, ~250 compiled, where inductor's
wrapper allocates ~500 tiny buffers per block); here one call is one native function,
written as scalar loops over one work buffer allocated per call (numba heap-allocates every
numpy temporary, and those allocations had cost more than the arithmetic): about 6 us per step
at N = 2 and 8 us at N = 3 on one core of an AMD EPYC (33 and 43 us with array temporaries).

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


# Everything below works on scalars or writes into arrays it is given, and step_kernel carves
# all its work arrays out of one buffer allocated once per call: in numba every numpy temporary
# (np.empty, np.minimum of an array, .copy(), an array returned by a helper) is a heap
# allocation, and with ~20 of them per substep the allocations, not the arithmetic, were the
# step's cost (33 us per step at N = 2 before the loops were written out).  The loops keep the
# arithmetic of the array version term by term, in the same order (x + a * b stays
# (x + a * b), not a fused or reassociated form), so results agree with integrate.step to
# float64 round-off.  Small products are written out because numba sends ``@`` to BLAS, whose
# call costs more than a 3x3 product.


@_njit
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@_njit
def _clip(v, lo, hi):
    """np.minimum(np.maximum(v, lo), hi) for one float."""
    v = v if v > lo else lo
    return v if v < hi else hi


@_njit
def _active(k, col, n):
    """Whether coordinate ``col`` (split order) moves body k: theta_j moves bodies 2j..,
    L_j moves bodies 2j+1..; the other Jacobian columns are zero and are skipped."""
    seg = k // 2
    if col < n:
        return col <= seg
    j = col - n
    return j < seg or (j == seg and k % 2 == 1)


@_njit
def _rigid_into(th, L, thd, Ld, C, pitch, link, mass, com, inertia, R, seg, body, Iw, J, M, b):
    """``rigid`` written into given arrays (all overwritten): R [3, 3]; seg [3, N, 3] (joint
    axes, origins, segment z axes); body [3, 2N, 3] (centre positions, forces F, moments);
    Iw [2N, 3, 3] (world inertias); J [2, 2N, 2N, 3] (Jv, Jw); M [2N, 2N]; b [2N]."""
    n = th.shape[0]
    nb = 2 * n
    axes, origins, Zs = seg[0], seg[1], seg[2]
    cpos, F, Nm = body[0], body[1], body[2]
    Jv, Jw = J[0], J[1]
    for r in range(3):
        for c in range(3):
            R[r, c] = 1.0 if r == c else 0.0
    ox, oy, oz = 0.0, 0.0, 0.0  # segment origin
    wx, wy, wz = 0.0, 0.0, 0.0  # angular velocity
    lx, ly, lz = 0.0, 0.0, 0.0  # angular acceleration
    gx, gy, gz = 0.0, 0.0, C[_G]  # origin acceleration, gravity as an upward base acceleration
    for i in range(n):
        c, s = math.cos(th[i]), math.sin(th[i])
        if pitch[i] == 1:  # rotation about the parent's y axis
            for r in range(3):
                r0, r2 = R[r, 0], R[r, 2]
                R[r, 0] = r0 * c - r2 * s
                R[r, 2] = r0 * s + r2 * c
            col = 1
        else:  # about the parent's z axis
            for r in range(3):
                r0, r1 = R[r, 0], R[r, 1]
                R[r, 0] = r0 * c + r1 * s
                R[r, 1] = r1 * c - r0 * s
            col = 2
        ex, ey, ez = R[0, col], R[1, col], R[2, col]
        Zx, Zy, Zz = R[0, 2], R[1, 2], R[2, 2]
        axes[i, 0], axes[i, 1], axes[i, 2] = ex, ey, ez
        origins[i, 0], origins[i, 1], origins[i, 2] = ox, oy, oz
        Zs[i, 0], Zs[i, 1], Zs[i, 2] = Zx, Zy, Zz
        jx, jy, jz = ex * thd[i], ey * thd[i], ez * thd[i]
        cx, cy, cz = _cross(wx, wy, wz, jx, jy, jz)
        lx, ly, lz = lx + cx, ly + cy, lz + cz
        wx, wy, wz = wx + jx, wy + jy, wz + jz
        D = L[i] + link[i]
        zx, zy, zz = _cross(wx, wy, wz, Zx, Zy, Zz)  # w x Z
        t0, t1, t2 = _cross(lx, ly, lz, Zx, Zy, Zz)
        u0, u1, u2 = _cross(wx, wy, wz, zx, zy, zz)
        wwx, wwy, wwz = t0 + u0, t1 + u1, t2 + u2
        px = gx + wwx * D + 2.0 * zx * Ld[i]  # acceleration of the segment's end
        py = gy + wwy * D + 2.0 * zy * Ld[i]
        pz = gz + wwz * D + 2.0 * zz * Ld[i]
        qx, qy, qz = ox + Zx * D, oy + Zy * D, oz + Zz * D  # the segment's end
        for j in range(2):
            k = 2 * i + j
            if j == 0:
                bx, by, bz, ax, ay, az = ox, oy, oz, gx, gy, gz
            else:
                bx, by, bz, ax, ay, az = qx, qy, qz, px, py, pz
            rx = R[0, 0] * com[k, 0] + R[0, 1] * com[k, 1] + R[0, 2] * com[k, 2]
            ry = R[1, 0] * com[k, 0] + R[1, 1] * com[k, 1] + R[1, 2] * com[k, 2]
            rz = R[2, 0] * com[k, 0] + R[2, 1] * com[k, 1] + R[2, 2] * com[k, 2]
            cpos[k, 0], cpos[k, 1], cpos[k, 2] = bx + rx, by + ry, bz + rz
            c1x, c1y, c1z = _cross(lx, ly, lz, rx, ry, rz)
            vx, vy, vz = _cross(wx, wy, wz, rx, ry, rz)
            c2x, c2y, c2z = _cross(wx, wy, wz, vx, vy, vz)
            F[k, 0] = mass[k] * (ax + c1x + c2x)
            F[k, 1] = mass[k] * (ay + c1y + c2y)
            F[k, 2] = mass[k] * (az + c1z + c2z)
            for a in range(3):  # R I R^T
                for e in range(3):
                    acc = 0.0
                    for c3 in range(3):
                        for d in range(3):
                            acc += R[a, c3] * inertia[k, c3, d] * R[e, d]
                    Iw[k, a, e] = acc
            I = Iw[k]
            hx = I[0, 0] * wx + I[0, 1] * wy + I[0, 2] * wz
            hy = I[1, 0] * wx + I[1, 1] * wy + I[1, 2] * wz
            hz = I[2, 0] * wx + I[2, 1] * wy + I[2, 2] * wz
            c3x, c3y, c3z = _cross(wx, wy, wz, hx, hy, hz)
            Nm[k, 0] = (I[0, 0] * lx + I[0, 1] * ly + I[0, 2] * lz) + c3x
            Nm[k, 1] = (I[1, 0] * lx + I[1, 1] * ly + I[1, 2] * lz) + c3y
            Nm[k, 2] = (I[2, 0] * lx + I[2, 1] * ly + I[2, 2] * lz) + c3z
        gx, gy, gz = px, py, pz
        ox, oy, oz = qx, qy, qz
    # Jacobian columns of every body (only the nonzero ones are filled and used: a zero column
    # adds exact zeros to M and b)
    for k in range(nb):
        sk = k // 2
        for j in range(n):
            if j <= sk:
                dx, dy, dz = cpos[k, 0] - origins[j, 0], cpos[k, 1] - origins[j, 1], \
                    cpos[k, 2] - origins[j, 2]
                Jv[k, j, 0], Jv[k, j, 1], Jv[k, j, 2] = _cross(axes[j, 0], axes[j, 1],
                                                                axes[j, 2], dx, dy, dz)
                for e in range(3):
                    Jw[k, j, e] = axes[j, e]
            if j < sk or (j == sk and k % 2 == 1):
                for e in range(3):
                    Jv[k, n + j, e] = Zs[j, e]
                    Jw[k, n + j, e] = 0.0
    for a in range(nb):
        b[a] = 0.0
        for c in range(nb):
            M[a, c] = 0.0
    for k in range(nb):
        mk = mass[k]
        I = Iw[k]
        for a in range(nb):
            if not _active(k, a, n):
                continue
            b[a] += (Jv[k, a, 0] * F[k, 0] + Jv[k, a, 1] * F[k, 1] + Jv[k, a, 2] * F[k, 2]) + (
                Jw[k, a, 0] * Nm[k, 0] + Jw[k, a, 1] * Nm[k, 1] + Jw[k, a, 2] * Nm[k, 2])
            ij0 = I[0, 0] * Jw[k, a, 0] + I[0, 1] * Jw[k, a, 1] + I[0, 2] * Jw[k, a, 2]
            ij1 = I[1, 0] * Jw[k, a, 0] + I[1, 1] * Jw[k, a, 1] + I[1, 2] * Jw[k, a, 2]
            ij2 = I[2, 0] * Jw[k, a, 0] + I[2, 1] * Jw[k, a, 1] + I[2, 2] * Jw[k, a, 2]
            for c2 in range(a, nb):
                if not _active(k, c2, n):
                    continue
                v = mk * (Jv[k, a, 0] * Jv[k, c2, 0] + Jv[k, a, 1] * Jv[k, c2, 1]
                          + Jv[k, a, 2] * Jv[k, c2, 2]) + (
                    Jw[k, c2, 0] * ij0 + Jw[k, c2, 1] * ij1 + Jw[k, c2, 2] * ij2)
                M[a, c2] += v
                if c2 != a:
                    M[c2, a] += v


@_njit
def rigid(th, L, thd, Ld, C, pitch, link, mass, com, inertia):
    """(M [2N, 2N], b [2N]) of eq. (5) in the split order [theta_1..N, L_1..N]."""
    n = th.shape[0]
    nb = 2 * n
    M = np.empty((nb, nb))
    b = np.empty(nb)
    _rigid_into(th, L, thd, Ld, C, pitch, link, mass, com, inertia, np.empty((3, 3)),
                np.empty((3, n, 3)), np.empty((3, nb, 3)), np.empty((nb, 3, 3)),
                np.empty((2, nb, nb, 3)), M, b)
    return M, b


@_njit
def _gj_eliminate(A, n):
    """Gauss-Jordan without pivoting on the rows of A [n, m] (left block n x n SPD), in place,
    as integrate._inverse_spd / _solve_spd.  At pivot k row k is exactly zero left of column k
    and (for [M | I]) in the identity columns n + k + 1 ..; dividing it or subtracting multiples
    of it leaves those columns as they are, so only columns k .. min(m, n + k + 1) - 1 are
    touched (the same numbers as whole-row operations, half the work)."""
    m = A.shape[1]
    for k in range(n):
        hi = min(m, n + k + 1)
        piv = A[k, k]
        for j in range(k, hi):
            A[k, j] = A[k, j] / piv
        for i in range(n):
            if i != k:
                f = A[i, k]
                for j in range(k, hi):
                    A[i, j] = A[i, j] - A[k, j] * f


@_njit
def _gj_inverse_into(M, A, Minv):
    """Minv = M^-1 (M SPD) by Gauss-Jordan on [M | I] in A [n, 2n], as integrate._inverse_spd."""
    n = M.shape[0]
    for i in range(n):
        for j in range(n):
            A[i, j] = M[i, j]
            A[i, n + j] = 1.0 if i == j else 0.0
    _gj_eliminate(A, n)
    for i in range(n):
        for j in range(n):
            Minv[i, j] = A[i, n + j]


@_njit
def _stop_impulses(thd, Ld, v_lo, v_hi, Minv, act, dv, G):
    """As integrate._stop_impulses, in place on thd, Ld [N]: keep v_lo <= L' <= v_hi by
    inelastic impulses on the active bellows (W_AA mu = clamp(L') - L', q' += M^-1 E_A mu).
    act, dv [N] and G [N, N + 1] are work arrays."""
    n = thd.shape[0]
    for i in range(n):
        act[i] = 0.0
    for _ in range(STOP_ITERS):
        anynew = False
        for i in range(n):
            dv[i] = _clip(Ld[i], v_lo[i], v_hi[i]) - Ld[i]
            if dv[i] != 0.0:
                act[i] = 1.0
                anynew = True
        if not anynew:
            break
        for i in range(n):
            for j in range(n):
                G[i, j] = Minv[n + i, n + j] * act[i] * act[j]
            G[i, i] += 1.0 - act[i]
            G[i, n] = dv[i] * act[i]
        _gj_eliminate(G, n)  # mu = G[:, n]
        for i in range(n):
            mu = G[i, n]
            for j in range(n):
                thd[j] += Minv[n + i, j] * mu
                Ld[j] += Minv[n + i, n + j] * mu


@_njit
def _geometry(L, C):
    """(phi, dphi/dL) of one bellows at length L."""
    c = (L * L - C[_B2]) * C[_KC] + 1.0
    phi = math.acos(_clip(c, -1.0, 1.0)) - C[_DELTA]
    s = 1.0 - c * c
    dphi = L / math.sqrt(s if s > 1e-12 else 1e-12) * C[_KD]
    return phi, dphi


@_njit
def _bouc_wen(beta, z, dpsi):
    """Eq. (3), exact (as integrate._bouc_wen), for one bellows."""
    s = math.copysign(1.0, dpsi)
    w = s * z
    w_lin = w + dpsi * s * (2.0 * beta)
    wp = max(w, 0.0)
    e = math.exp(wp - max(w_lin, 0.0))
    w_new = (1.0 - (1.0 - wp) * e) + min(w_lin, 0.0)
    return min(max(s * w_new, -1.0), 1.0)


@_njit
def step_kernel(x, u, C, d_th, pitch, link, mass, com, inertia):
    n = x.shape[0] // 6
    nb = 2 * n
    # all work arrays are views into one buffer (one allocation per call; see above)
    nv = 18  # per-bellows vectors below
    ws = np.empty(nv * n + 3 * nb + 9 + 9 * n + 18 * nb + 10 * nb * nb + n * (n + 1))
    o = 0
    vec = ws[o:o + nv * n].reshape(nv, n)
    o += nv * n
    th, thd, L, Ld, P, z = vec[0], vec[1], vec[2], vec[3], vec[4], vec[5]
    tau, m_in, m_out, phi, dphi, logV = vec[6], vec[7], vec[8], vec[9], vec[10], vec[11]
    c_th, c_L, v_lo, v_hi, act, dv = vec[12], vec[13], vec[14], vec[15], vec[16], vec[17]
    vb = ws[o:o + 3 * nb].reshape(3, nb)
    o += 3 * nb
    rhs, qdd, b = vb[0], vb[1], vb[2]
    R = ws[o:o + 9].reshape(3, 3)
    o += 9
    seg = ws[o:o + 9 * n].reshape(3, n, 3)
    o += 9 * n
    body = ws[o:o + 9 * nb].reshape(3, nb, 3)
    o += 9 * nb
    Iw = ws[o:o + 9 * nb].reshape(nb, 3, 3)
    o += 9 * nb
    J = ws[o:o + 6 * nb * nb].reshape(2, nb, nb, 3)
    o += 6 * nb * nb
    MM = ws[o:o + 2 * nb * nb].reshape(2, nb, nb)
    o += 2 * nb * nb
    M, Minv = MM[0], MM[1]
    A = ws[o:o + 2 * nb * nb].reshape(nb, 2 * nb)
    o += 2 * nb * nb
    G = ws[o:o + n * (n + 1)].reshape(n, n + 1)

    LMIN, LMAX, AREA, VDEAD, PATM = C[_LMIN], C[_LMAX], C[_AREA], C[_VDEAD], C[_PATM]
    h = C[_H]
    inv_h = 1.0 / h
    for i in range(n):
        th[i], thd[i] = x[6 * i], x[6 * i + 1]
        L[i] = _clip(x[6 * i + 2], LMIN, LMAX)
        Ld[i], P[i], z[i] = x[6 * i + 3], x[6 * i + 4], x[6 * i + 5]
        tau[i] = _clip(u[2 * i], -C[_TAUMAX], C[_TAUMAX])
        md = _clip(u[2 * i + 1], -C[_MDOTMAX], C[_MDOTMAX])
        m_in[i] = md if md > 0.0 else 0.0
        m_out[i] = md if md < 0.0 else 0.0
        phi[i], dphi[i] = _geometry(L[i], C)
        logV[i] = math.log(VDEAD + L[i] * AREA)
        c_th[i] = 0.0
        c_L[i] = 0.0
    for i in range(nb):
        for j in range(nb):
            Minv[i, j] = 0.0
    k, every = int(C[_NSUB]), int(C[_EVERY])
    for s in range(k):
        if s % every == 0:
            _rigid_into(th, L, thd, Ld, C, pitch, link, mass, com, inertia, R, seg, body, Iw,
                        J, M, b)
            _gj_inverse_into(M, A, Minv)
            for i in range(n):
                c_th[i] = tau[i] - b[i]
                c_L[i] = -b[n + i]
        for i in range(n):
            F = ((phi[i] - C[_PHI0]) * C[_APHI] + z[i] * C[_AZ]) * dphi[i]  # eq. (2) via dphi/dL
            rhs[i] = c_th[i] - d_th[i] * thd[i]
            rhs[n + i] = (c_L[i] + P[i] * AREA) - F - Ld[i] * C[_DAMPL]
        for i in range(nb):  # q'' = M^-1 rhs
            acc = 0.0
            for j in range(nb):
                acc += Minv[i, j] * rhs[j]
            qdd[i] = acc
        for i in range(n):
            thd[i] = thd[i] + qdd[i] * h
            Ld[i] = Ld[i] + qdd[n + i] * h
            v_hi[i] = (LMAX - L[i]) * inv_h
            v_lo[i] = (LMIN - L[i]) * inv_h
        _stop_impulses(thd, Ld, v_lo, v_hi, Minv, act, dv, G)
        for i in range(n):
            th[i] = th[i] + thd[i] * h
            Lp = L[i] + Ld[i] * h
            Lc = _clip(Lp, LMIN, LMAX)
            d = Lp - Lc
            sgn = 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)
            t = Ld[i] * sgn
            Ld[i] = Ld[i] - sgn * (t if t > 0.0 else 0.0)
            phi_new, dphi[i] = _geometry(Lc, C)
            V_new = VDEAD + Lc * AREA  # eq. (4): volume term exactly, valve flow by Euler
            logV_new = math.log(V_new)
            Pabs = (P[i] + PATM) * math.exp((logV[i] - logV_new) * C[_KAPPA])
            flow = m_in[i] + m_out[i] * (1.0 if P[i] > 0.0 else 0.0)
            Pn = Pabs + flow / V_new * C[_FLOWGAIN]
            P[i] = (Pn if Pn > 0.0 else 0.0) - PATM
            z[i] = _bouc_wen(C[_BETA], z[i], phi_new - phi[i])
            L[i], phi[i], logV[i] = Lc, phi_new, logV_new
    for i in range(n):
        hi_ = C[_LMAXIN] - L[i]
        lo_ = C[_LMININ] - L[i]
        v_hi[i] = (hi_ if hi_ > 0.0 else 0.0) * C[_BIG]
        v_lo[i] = (lo_ if lo_ < 0.0 else 0.0) * C[_BIG]
    _stop_impulses(thd, Ld, v_lo, v_hi, Minv, act, dv, G)
    out = np.empty(6 * n)
    for i in range(n):
        out[6 * i], out[6 * i + 1], out[6 * i + 2] = th[i], thd[i], L[i]
        out[6 * i + 3], out[6 * i + 4], out[6 * i + 5] = Ld[i], P[i], z[i]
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
