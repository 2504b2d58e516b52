"""The compact robust policy: the student inside an endpoint disturbance observer whose rigid-body
terms are closed-form polynomials, written so that the exported graph has about a hundred nodes.

Why not the teacher's observer.  ``hybridrl.teachers.observer`` predicts the velocity at step k
from the state at k-1 with the plant's own 5 ms step (20 substeps, 4 refreshes of M, C q' + G,
end-stop impulses) and reads the load from the miss.  Exported, that step unrolls into ~7,400
ONNX nodes at N = 2 (~10,000 at N = 3); ONNX Runtime spends ~0.45 us per node on one core of the
AMD EPYC here (a chain of tiny ``Add`` nodes: 9 / 32 / 97 us for 1 / 50 / 200 nodes), so the file
took 2-11 ms per decision, over the 5 ms control step on the slower CPUs.  A deployable file is
paid by the node, and the one-step prediction needs neither the substeps nor the stops:

**The endpoint observer.**  Both ends of the step are measured.  Eq. (5) with the unknown
generalized force tau_ext, integrated over the step (trapezoidal rule on the forces, M at the
end),

    M(q_k) (q'_k - q'_{k-1}) / dt  ~  1/2 sum_{e = k-1, k} (tau_gen,e + d_hat - b_e - F_e - B q'_e)
                                       + (tau_ext - d_hat),        b = C(q, q') q' + G(q),

so the residual

    r_k = M(q_k) (q'_k - q'_{k-1}) / dt - 1/2 sum_e (tau_gen,e + d_hat - b_e - F_e - B q'_e)
          + (tau + d_hat_theta - sat(tau + d_hat_theta))                              [joints]

reads tau_ext - d_hat, as the teacher's observer's does (the last term: the part of the
estimate the torque saturation cut off), and the same filter, limits and jump guard follow:
d_hat <- clip(d_hat + dt / T_o r).  tau_gen,e = [sat(tau + d_hat_theta), A P_e + d_hat_L] with
P measured at both ends, so no chamber step is needed; F_e = alpha K_phi (phi(L_e) - phi_rest)
dphi/dL, eq. (2)'s elastic crease force at both ends.  Eq. (2)'s Bouc-Wen part (1 - alpha)
K_phi z dphi/dL (1.5 % of K_phi here, z not measured) is left to the estimate: it varies on the
bellows' slow time scale and d_hat_L absorbs it like a load, as the correction then cancels it.
Measured in closed loop (the committed students, 200-300 goals per condition, seed 1000):
N = 2 at 0.25 kg with masses x1.4 100 %, 0.45 kg 99.7 %, 0.35 kg with masses x1.6 86.0 %
with z modelled by eq. (3) and without it alike (86.3 %), and the teacher's observer 86.3 %;
N = 3 at 0.35 kg with masses x1.6 66.0 / 63.5 % (with / without z) against 65.0 %.  Dropping
z removes eq. (3)'s 20-node update from the graph and z from the carry.

**Closed-form rigid terms.**  For a chain of revolute and prismatic joints, M(q) and b(q, q')
are polynomials: M in (cos, sin) of the angles that change it (degree <= 2 per angle: products of
two rotation entries) and in the extensions L (total degree <= 2: products of two positions);
b = C q' + G the same times the velocity pairs q'_i q'_j (its Christoffel symbols are
derivatives of M) plus G.  The base yaw (about gravity) drops out.  ``closed_form(p)`` finds
the coefficients by least squares against the reference ``plant.dynamics.rigid_terms`` (the
recursive Newton-Euler / composite-rigid-body implementation, tested against Pinocchio) on
random states in float64, keeps the monomials with non-zero coefficients (34 of 250 for M, 113
of 5,500 for b at N = 3) and refuses a fit whose error on fresh states exceeds 1e-10 of the
terms' scale: the polynomial *is* M and b, to float64 rounding, not an approximation.  In the
graph every monomial is a product of base variables built by a balanced product tree (three
levels of Gather-Gather-Mul), and r is one MatMul of all of them.

**Safety layer** (``safety=True``): the adjacent-bellows bound on the final torque of each
pitch joint, a braking-distance barrier on the measured state,

    h = theta_L - |theta| - v dt - v^2 / (2 a_b),   v = max(sign(theta) theta', 0),
    theta_L = touching angle - margin,

caps the torque toward the bound at k_h h (normalized), so that where h < 0 it brakes at full
torque away from the bound; the yaw joints (which never bring bellows together) and the
pressures (clipped to [0, P_max] by the action's range) pass unchanged.  It is part of the
exported graph.

Signature (as ``hybridrl.robust``): (observation [B, D], carry [B, C]) -> (action [B, 2N],
carry_next [B, C]), C = 8N + 4,

    carry = [d_hat / lim (2N, q order; lim = tau_max on joints, A P_max on bellows) |
             x_prev (5N, the measured [theta, theta', L, L', P] of the previous call) |
             a_tau_prev (N, the normalized torque applied since) | valid (1) | w (3, goal shift)]

zeros at reset.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from torch import nn

from .plant.kinematics import touching_angle
from .plant.params import ArmParams

FIT_TOL = 1e-10  # relative error of the closed form on fresh states above which it is refused
PRUNE_TOL = 1e-12  # relative size below which a monomial's coefficient is zero


def carry_dim(n: int) -> int:
    """C = 8N + 4 (module docstring)."""
    return 8 * n + 4


def carry_layout(n: int) -> dict:
    """Slices of the carry [B, C] by name (module docstring)."""
    return {"d_hat": [0, 2 * n], "x_prev": [2 * n, 7 * n], "a_tau_prev": [7 * n, 8 * n],
            "valid": [8 * n, 8 * n + 1], "w_goal": [8 * n + 1, 8 * n + 4]}


# ---------------------------------------------------------------------------------------------
# closed-form M(q), b(q, q'): identification against the reference implementation
# ---------------------------------------------------------------------------------------------
# the (cos, sin) monomials of one angle with degree <= 2, independent as functions: 1, c, s,
# c^2, c s (s^2 = 1 - c^2), as exponent pairs (a, b) of c^a s^b
TRIG_MONOS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1))


@lru_cache(maxsize=8)
def closed_form(p: ArmParams, seed: int = 0) -> dict:
    """The polynomial closed forms of M(q) [2N, 2N] and b(q, q') [2N] (module docstring).

    b is quadratic in q': b = G(q) + sum_{a <= c} Gamma_ac(q) q'_a q'_c, so each coefficient
    function is read off the reference at q' = 0, e_a and e_a + e_c on the same random
    configurations and fitted on the geometric monomials by least squares (float64).
    Returns {"angles": joints whose angle enters, "u_center", "u_scale": L -> u = (L - c) / s,
    "M_monos": list of monomials, "M_coef": [n_M, 2N, 2N], "b_monos", "b_coef": [n_b, 2N],
    "fit_error": {"M", "b"}}.  A monomial is a tuple of factors ("c", i) / ("s", i) (joint i's
    angle), ("u", j) (segment j's normalized extension), ("qd", k) (q order), each repeated by
    its power.  Raises ValueError when the fit on fresh states is worse than ``FIT_TOL``."""
    from .plant.dynamics import rigid_terms

    n, nq = p.n, p.nq
    rng = np.random.default_rng(seed)

    def configs(S):
        th = rng.uniform(-math.pi, math.pi, (S, n))
        L = rng.uniform(p.L_min, p.L_max, (S, n))
        q = np.zeros((S, nq))
        q[:, 0::2], q[:, 1::2] = th, L
        return th, L, q

    def terms(q, qd):
        with torch.no_grad():
            M, b = rigid_terms(p, torch.from_numpy(q), torch.from_numpy(qd))
        return M.numpy(), b.numpy()

    # the angles that enter (the base yaw, about gravity, never does)
    th, L, q = configs(64)
    qd = rng.normal(0.0, 1.0, (64, nq))
    M1, b1 = terms(q, qd)
    angles = []
    for i in range(n):
        q2 = q.copy()
        q2[:, 2 * i] += 0.7
        M2, b2 = terms(q2, qd)
        if np.abs(M1 - M2).max() > 1e-12 or np.abs(b1 - b2).max() > 1e-12:
            angles.append(i)
    if len(angles) > 2:
        raise ValueError(f"closed_form: N = {n} has {len(angles)} angles entering M and b; the "
                         "polynomial closed form is built for at most 2 (N <= 3)")
    uc, us = 0.5 * (p.L_min + p.L_max), 0.5 * (p.L_max - p.L_min)
    # geometric monomials: trig (per angle) x L monomials of total degree <= 2
    trig = [()]
    for i in angles:
        trig = [t + (("c", i),) * a + (("s", i),) * bb for t in trig for a, bb in TRIG_MONOS]
    lmon = [()] + [(("u", j),) for j in range(n)] + [(("u", j), ("u", k)) for j in range(n)
                                                      for k in range(j, n)]
    geo = [t + m for t in trig for m in lmon]
    pairs = [(a, c) for a in range(nq) for c in range(a, nq)]

    def values(monos, th, L, qd):
        q = np.zeros((th.shape[0], nq))
        q[:, 0::2], q[:, 1::2] = th, L
        return _monomial_values(monos, q, qd, uc, us)

    S = max(200, 4 * len(geo))
    th, L, q = configs(S)
    X = values(geo, th, L, np.zeros((S, nq)))
    scale = np.sqrt((X ** 2).mean(0))[:, None]
    zero = np.zeros((S, nq))
    M, G = terms(q, zero)
    Y = {(): G}  # b's coefficient function per velocity monomial
    unit = {}
    for a in range(nq):
        e = zero.copy()
        e[:, a] = 1.0
        unit[a] = terms(q, e)[1] - G  # Gamma_aa
        Y[(("qd", a), ("qd", a))] = unit[a]
    for a, c in pairs:
        if a != c:
            e = zero.copy()
            e[:, a] = e[:, c] = 1.0
            Y[(("qd", a), ("qd", c))] = terms(q, e)[1] - G - unit[a] - unit[c]
    ref = max(np.abs(M).max(), 1e-300)

    def fit(target, tol_ref):
        coef, *_ = np.linalg.lstsq(X, target, rcond=None)
        keep = np.abs(coef * scale).max(1) > PRUNE_TOL * tol_ref
        if not keep.any():
            return [], np.zeros((0, target.shape[1]))
        coef_k, *_ = np.linalg.lstsq(X[:, keep], target, rcond=None)
        return [m for m, k in zip(geo, keep) if k], coef_k

    M_monos, M_coef = fit(M.reshape(S, -1), ref)
    bref = max(max(np.abs(v).max() for v in Y.values()), 1e-300)
    b_monos, b_rows = [], []
    for v, target in Y.items():
        monos, coef = fit(target, bref)
        b_monos += [g + v for g in monos]
        b_rows.append(coef)
    b_coef = np.concatenate(b_rows) if b_rows else np.zeros((0, nq))
    # fresh states, random velocities: the closed form against the reference
    th2, L2, q2 = configs(500)
    qd2 = rng.normal(0.0, 1.0, (500, nq))
    M2, b2 = terms(q2, qd2)
    errM = np.abs(values(M_monos, th2, L2, qd2) @ M_coef - M2.reshape(500, -1)).max() / np.abs(M2).max()
    errb = np.abs(values(b_monos, th2, L2, qd2) @ b_coef - b2).max() / np.abs(b2).max()
    if not (errM <= FIT_TOL and errb <= FIT_TOL):
        raise ValueError(f"closed_form: the polynomial M, b miss the reference by {errM:.2e}, "
                         f"{errb:.2e} (relative) on fresh states; allowed: <= {FIT_TOL}")
    return {"angles": angles, "u_center": uc, "u_scale": us, "M_monos": M_monos,
            "M_coef": M_coef.reshape(len(M_monos), nq, nq), "b_monos": b_monos,
            "b_coef": b_coef, "fit_error": {"M": float(errM), "b": float(errb)}}


def _monomial_values(monos, q: np.ndarray, qd: np.ndarray, u_center: float,
                     u_scale: float) -> np.ndarray:
    """The closed form's monomials (``closed_form``'s factor tuples) at q, qd [S, 2N] (float64)
    -> [S, len(monos)]."""
    n = q.shape[1] // 2
    base = {}
    for i in range(n):
        base[("c", i)], base[("s", i)] = np.cos(q[:, 2 * i]), np.sin(q[:, 2 * i])
        base[("u", i)] = (q[:, 2 * i + 1] - u_center) / u_scale
    for k in range(2 * n):
        base[("qd", k)] = qd[:, k]
    out = np.ones((q.shape[0], len(monos)))
    for c, m in enumerate(monos):
        for f in m:
            out[:, c] *= base[f]
    return out


def closed_form_terms(cf: dict, q: np.ndarray, qd: np.ndarray):
    """M [S, 2N, 2N] and b [S, 2N] of the closed form ``cf`` (``closed_form``) at q, qd [S, 2N]
    (float64 numpy): the polynomials evaluated directly, for checks against the reference."""
    uc, us = cf["u_center"], cf["u_scale"]
    M = np.einsum("sm,mij->sij", _monomial_values(cf["M_monos"], q, qd, uc, us), cf["M_coef"])
    return M, _monomial_values(cf["b_monos"], q, qd, uc, us) @ cf["b_coef"]


# ---------------------------------------------------------------------------------------------
# the compact composition
# ---------------------------------------------------------------------------------------------
class _Lin:
    """Builder of the first Gemm: named output columns, each a linear function of
    v = [observation | carry] plus a bias, grouped for one Split."""

    def __init__(self, width: int):
        self.width, self.groups = width, {}

    def add(self, group: str, name, weights: dict, bias: float = 0.0):
        self.groups.setdefault(group, []).append((name, weights, bias))

    def build(self, order):
        rows, bias, index, sizes = [], [], {}, []
        for g in order:
            cols = self.groups.get(g, [])
            sizes.append(len(cols))
            for k, (name, w, b) in enumerate(cols):
                r = np.zeros(self.width)
                for i, c in w.items():
                    r[i] += c
                rows.append(r)
                bias.append(b)
                index[(g, name)] = k
        return np.array(rows), np.array(bias), index, sizes


class CompactRobustPolicy(nn.Module):
    """``student`` (a ``StudentActor``) inside the endpoint disturbance observer with the
    closed-form rigid terms and, with ``safety``, the braking barrier on the pitch torques
    (module docstring).  Same settings as ``hybridrl.robust.RobustPolicy`` (T_o, T_o_bellows,
    channels, jump_limit, T_i, gate, w_max, p_ee, p_goal); safety_margin (rad): theta_L = the
    touching angle less it; brake_accel (rad/s^2): a_b; safety_gain (1/rad): k_h.
    (observation [B, D], carry [B, 8N + 4]) -> (action [B, 2N], carry_next), float32 (``dtype``
    for checks in float64)."""

    def __init__(self, student, p: ArmParams, student_obs_dim: int, T_o: float = 0.04,
                 T_o_bellows: float = 0.10, channels: str = "all", jump_limit: float = 20.0,
                 T_i: float = 0.5, gate: float = 0.03, w_max: float = 0.03, p_ee=None,
                 p_goal=None, safety: bool = True, safety_margin: float = 0.08,
                 brake_accel: float = 20.0, safety_gain: float = 20.0,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        if not (T_o >= p.dt and T_o_bellows >= p.dt):
            raise ValueError(f"T_o={T_o!r} and T_o_bellows={T_o_bellows!r} s must be >= dt = "
                             f"{p.dt} s (the filter's step)")
        if channels not in ("joints", "all"):
            raise ValueError(f"channels={channels!r}; allowed: ('joints', 'all')")
        if not (jump_limit > 0):
            raise ValueError(f"jump_limit={jump_limit!r} must be > 0")
        if not (T_i == 0 or T_i >= p.dt) or not (gate > 0 and w_max >= 0):
            raise ValueError(f"T_i={T_i!r} s must be 0 (off) or >= dt = {p.dt} s, gate={gate!r} "
                             f"m > 0 and w_max={w_max!r} m >= 0")
        if not (safety_margin >= 0 and brake_accel > 0 and safety_gain > 0):
            raise ValueError(f"safety_margin={safety_margin!r} rad must be >= 0, brake_accel="
                             f"{brake_accel!r} rad/s^2 and safety_gain={safety_gain!r} 1/rad > 0")
        if getattr(student, "goal_error", False) or student.activation not in ("relu", "tanh"):
            raise ValueError("CompactRobustPolicy folds relu / tanh students without goal_error; "
                             f"got goal_error={student.goal_error}, "
                             f"activation={student.activation!r}")
        n, nq, D_s = p.n, p.nq, int(student_obs_dim)
        self.p, self.n, self.student_obs_dim, self.dtype = p, n, D_s, dtype
        self.p_ee = list(p_ee) if p_ee is not None else [4 * n, 4 * n + 3]
        self.p_goal = list(p_goal) if p_goal is not None else [4 * n + 3, 4 * n + 6]
        self.settings = {"T_o": float(T_o), "T_o_bellows": float(T_o_bellows),
                         "channels": channels, "jump_limit": float(jump_limit),
                         "T_i": float(T_i), "gate": float(gate), "w_max": float(w_max),
                         "p_ee": self.p_ee, "p_goal": self.p_goal, "safety": bool(safety),
                         "safety_margin": float(safety_margin),
                         "brake_accel": float(brake_accel), "safety_gain": float(safety_gain)}
        self.T_i, self.gate, self.w_max, self.safety = float(T_i), float(gate), float(w_max), \
            bool(safety)
        cf = closed_form(p)
        self.fit_error = cf["fit_error"]
        D, C = D_s + 5 * n, carry_dim(n)
        self.obs_dim, self.carry_dim = D, C
        lay = carry_layout(n)
        xm = D_s  # the measured state [theta, theta', L, L', P] per segment: obs[D_s:]
        xp, dh, ap = D + lay["x_prev"][0], D + lay["d_hat"][0], D + lay["a_tau_prev"][0]
        valid, wg = D + lay["valid"][0], D + lay["w_goal"][0]

        def meas(e, i, k):  # column of v holding field k of segment i at endpoint e
            return (xp if e == 0 else xm) + 5 * i + k

        uc, us = cf["u_center"], cf["u_scale"]
        lin = _Lin(D + C)
        lin.add("base", "one", {}, 1.0)
        for e in (0, 1):
            for j in range(n):
                lin.add("base", ("u", e, j), {meas(e, j, 2): 1.0 / us}, -uc / us)
            for k in range(nq):
                i, f = k // 2, (1 if k % 2 == 0 else 3)
                lin.add("base", ("qd", e, k), {meas(e, i, f): 1.0})
            for j in range(n):
                lin.add("base", ("P", e, j), {meas(e, j, 4): 1.0})
        for k in range(nq):
            i, f = k // 2, (1 if k % 2 == 0 else 3)
            lin.add("base", ("dqd", k), {meas(1, i, f): 1.0, meas(0, i, f): -1.0})
        for j in range(n):
            lin.add("base", ("tau_aug", j), {ap + j: p.tau_max, dh + 2 * j: p.tau_max})
        lim = np.array([p.tau_max if k % 2 == 0 else p.area * p.P_max for k in range(nq)])
        for k in range(nq):
            lin.add("base", ("d", k), {dh + k: lim[k]})
        th_s = list(range(0, 4 * n, 4)) if student.encode == "sincos" else []
        rest = [i for i in range(D_s) if i not in th_s]
        for i in rest:
            lin.add("base", ("o", i), {i: 1.0})
        # the angles for Cos / Sin: the closed form's at both ends, then the student's
        for e in (0, 1):
            for i in cf["angles"]:
                lin.add("ang", ("th", e, i), {meas(e, i, 0): 1.0})
        for i in th_s:
            lin.add("ang", ("ths", i), {i: 1.0})
        kc, c0 = 0.5 / p.R_plate ** 2, 1.0 - p.b_crease ** 2 * 0.5 / p.R_plate ** 2
        for e in (0, 1):
            for j in range(n):
                lin.add("L", (e, j), {meas(e, j, 2): math.sqrt(kc)})
        for e in (0, 1):
            for j in range(n):
                lin.add("kdL", (e, j), {meas(e, j, 2): -1.0 / p.R_plate ** 2})
        self._c0 = c0
        for j in range(n):
            lin.add("tau_aug", j, {ap + j: p.tau_max, dh + 2 * j: p.tau_max})
        lin.add("valid", 0, {valid: 1.0})
        for k in range(nq):
            lin.add("dn", k, {dh + k: 1.0})
        BIG = 1e30
        lin.add("base", "inv", {valid: -BIG}, BIG)  # 0 when valid, 1e30 at the first call
        ge, pe = self.p_goal[0], self.p_ee[0]
        k_i = p.dt / T_i if T_i > 0 else 0.0
        for k in range(3):
            lin.add("base", ("e", k), {ge + k: 1.0, pe + k: -1.0})
            lin.add("wlin", k, {wg + k: 1.0, ge + k: k_i, pe + k: -k_i})
        # the safety layer, per action channel and side (+: toward +theta_L, -: toward
        # -theta_L): k_h (theta_L -+ theta) and the velocity toward the bound, +-theta'
        # (non-pitch channels: a bound 1e6 away, no velocity)
        kh = float(safety_gain)
        for side in (1.0, -1.0):
            for k in range(nq):
                i = k // 2
                if k % 2 == 0 and p.is_pitch(i):
                    thL = touching_angle(p, i) - safety_margin
                    lin.add("base", ("sbound", side, k), {xm + 5 * i: -side * kh}, kh * thL)
                else:
                    lin.add("base", ("sbound", side, k), {}, 1e6)
        for side in (1.0, -1.0):
            for k in range(nq):
                i = k // 2
                pitch = k % 2 == 0 and p.is_pitch(i)
                lin.add("svel", (side, k), {xm + 5 * i + 1: side} if pitch else {})
        self._groups = ["base", "ang", "L", "kdL", "tau_aug", "dn", "wlin", "svel"]
        W, bvec, index, sizes = lin.build(self._groups)
        self._sizes = sizes
        f64 = torch.float64
        self.register_buffer("W_lin", torch.tensor(W, dtype=f64).to(dtype))
        self.register_buffer("b_lin", torch.tensor(bvec, dtype=f64).to(dtype))
        # the base vector X0 = [base | cos(ang) | sin(ang) | acos (2N) | dphi (2N) | z_k (N) |
        # tau_c (N)]: column of each named base variable
        nb, na = sizes[0], sizes[1]
        col = {name: index[("base", name)] for g, name in
               [(g, nm) for g in ["base"] for (nm, _, _) in lin.groups["base"]]}
        ang_names = [nm for (nm, _, _) in lin.groups.get("ang", [])]
        for k, nm in enumerate(ang_names):
            col[("cos",) + nm] = nb + k
            col[("sin",) + nm] = nb + na + k
        o = nb + 2 * na
        for e in (0, 1):
            for j in range(n):
                col[("acos", e, j)] = o + e * n + j
                col[("dphi", e, j)] = o + 2 * n + e * n + j
        o += 4 * n
        for j in range(n):
            col[("tau_c", j)] = o + j
        o += n
        for k, (nm, _, _) in enumerate(lin.groups.get("svel", [])):
            col[("v",) + nm] = o + k  # relu(svel): the velocity toward the bound
        x0_width = o + len(lin.groups.get("svel", []))
        # r = sum over monomials (tuples of X0 columns) of coefficient rows [2N]
        # the MatMul's outputs: [r (2N) | cap_hi (2N) | cap_lo (2N) | |e|^2 (1)]
        n_out = 3 * nq + 1
        terms: dict = {}

        def add(mono, row, at: int = 0):
            key = tuple(sorted(mono))
            full = np.zeros(n_out)
            full[at:at + len(row)] = row
            terms[key] = terms.get(key, np.zeros(n_out)) + full

        def factor(f, e):
            kind, i = f
            if kind in ("c", "s"):
                return col[("cos" if kind == "c" else "sin", "th", e, i)]
            if kind == "u":
                return col[("u", e, i)]
            return col[("qd", e, i)]

        one = col["one"]
        for m, coef in zip(cf["b_monos"], cf["b_coef"]):  # 1/2 (b_{k-1} + b_k)
            for e in (0, 1):
                add([factor(f, e) for f in m] or [one], 0.5 * coef)
        for m, coef in zip(cf["M_monos"], cf["M_coef"]):  # M(q_k) (q'_k - q'_{k-1}) / dt
            for j in range(nq):
                add([factor(f, 1) for f in m] + [col[("dqd", j)]], coef[:, j] / p.dt)
        K_phi_a = p.alpha * p.K_phi
        phi_rest = math.acos(1 - (p.b_crease ** 2 - p.L_rest ** 2) / (2 * p.R_plate ** 2))
        damp = [p.damp_theta[i] if k % 2 == 0 else p.damp_L for k in range(nq)
                for i in [k // 2]]
        for e in (0, 1):
            for j in range(n):
                eL = np.zeros(nq)
                eL[2 * j + 1] = 0.5
                # 1/2 F_e, F = alpha K_phi (phi - phi_rest) dphi/dL: eq. (2) without the
                # Bouc-Wen part, which the estimate absorbs (module docstring)
                # (phi = acos(.) - delta: the delta cancels against phi_rest's)
                add([col[("acos", e, j)], col[("dphi", e, j)]], K_phi_a * eL)
                add([col[("dphi", e, j)]], -K_phi_a * phi_rest * eL)
                add([col[("P", e, j)]], -p.area * eL)  # - 1/2 A P_e
            for k in range(nq):
                ek = np.zeros(nq)
                ek[k] = 0.5 * damp[k]
                add([col[("qd", e, k)]], ek)  # + 1/2 B q'_e
        for j in range(n):
            ej = np.zeros(nq)
            ej[2 * j] = 1.0
            add([col[("tau_c", j)]], -2.0 * ej)  # - sat(tau + d) and the saturation term
            add([col[("tau_aug", j)]], ej)
            eL = np.zeros(nq)
            eL[2 * j + 1] = 1.0
            add([col[("d", 2 * j + 1)]], -eL)  # - d_hat_L (inside tau_gen)
        add([col["inv"]], np.ones(nq))  # 1e30 on every channel at the first call: refused
        # the safety layer's caps: k_h (theta_L -+ theta) - k_h (v dt + v^2 / (2 a_b)), the low
        # side negated
        kh_dt, kh_2ab = kh * p.dt, kh * 0.5 / float(brake_accel)
        for si, side in enumerate((1.0, -1.0)):
            for k in range(nq):
                at = nq + si * nq + k
                vk = col[("v", side, k)]
                add([col[("sbound", side, k)]], [side], at)
                add([vk], [-side * kh_dt], at)
                add([vk, vk], [-side * kh_2ab], at)
        for k in range(3):
            add([col[("e", k)], col[("e", k)]], [1.0], 3 * nq)
        # every monomial as the product of its factors: one GatherElements of X0's columns
        # (each monomial padded with the column of ones to the largest degree), a ReduceProd
        # over the factors, one MatMul (ONNX Runtime's Gather copies element by element at
        # ~9 ns each here, GatherElements at ~0.6 ns: a product tree of Gathers cost 14 us)
        monos = sorted(terms)
        deg = max(len(m) for m in monos)
        fac = np.full((deg, len(monos)), one, dtype=np.int64)
        for k, m in enumerate(monos):
            fac[:len(m), k] = m
        self._deg, self._n_monos = deg, len(monos)
        self.register_buffer("fac_idx", torch.tensor(fac.reshape(1, -1), dtype=torch.long))
        colV = {m: k for k, m in enumerate(monos)}
        width = len(monos)
        # the observer's filter, in the carry's normalized units: dn <- clip(dn + g r / lim, -1, 1)
        # with g = dt / T_o on the active channels; the jump guard |r| <= jump_limit lim reads
        # |g r / lim| <= jump_limit g (a channel left out, g = 0, keeps its own guard on r)
        mask = np.array([1.0 if (k % 2 == 0 or channels == "all") else 0.0 for k in range(nq)])
        gain = mask * np.array([p.dt / T_o if k % 2 == 0 else p.dt / T_o_bellows
                                for k in range(nq)])
        scale = np.where(gain > 0, gain, 1.0) / lim  # r -> the checked, scaled residual
        W_r = np.zeros((width, n_out))
        for m, row in terms.items():
            W_r[colV[m]] += row
        W_r[:, :nq] *= scale
        self.n_monomials = len(terms)
        self.register_buffer("W_r", torch.tensor(W_r, dtype=f64).to(dtype))
        self.register_buffer("jlim", torch.tensor(jump_limit * lim * scale, dtype=f64).to(dtype))
        self.register_buffer("active", torch.tensor(mask, dtype=f64).to(dtype))
        self._all_active = bool(mask.all())
        self.register_buffer("lim", torch.tensor(lim, dtype=f64).to(dtype))
        # the student, its input normalization folded into the first layer (float64)
        lins = [m for m in student.trunk if isinstance(m, nn.Linear)] + [student.head]
        Ws = [m.weight.detach().double() for m in lins]
        bs = [m.bias.detach().double() for m in lins]
        mean, std = student.obs_mean.double(), student.obs_std.double()
        W0, b0 = Ws[0] / std, bs[0] - (Ws[0] / std) @ mean
        # the encoded input: [sin(th_s), cos(th_s), rest] -> X0 columns
        W0x = torch.zeros(W0.shape[0], x0_width, dtype=f64)
        ns = len(th_s)
        for k, i in enumerate(th_s):
            W0x[:, col[("sin", "ths", i)]] += W0[:, k]
            W0x[:, col[("cos", "ths", i)]] += W0[:, ns + k]
        for k, i in enumerate(rest):
            W0x[:, col[("o", i)]] += W0[:, 2 * ns + k]
        W0w = torch.stack([W0[:, 2 * ns + rest.index(ge + k)] for k in range(3)], 1)
        self.register_buffer("W0x", W0x.to(dtype))
        self.register_buffer("W0w", W0w.to(dtype))
        self.register_buffer("b0", b0.to(dtype))
        A = nq
        self._relu = student.activation == "relu"
        self.hidden = nn.ModuleList()
        for W_l, b_l in zip(Ws[1:-1], bs[1:-1]):
            m = nn.Linear(W_l.shape[1], W_l.shape[0]).to(dtype)
            with torch.no_grad():
                m.weight.copy_(W_l)
                m.bias.copy_(b_l)
            self.hidden.append(m)
        self.head = nn.Linear(Ws[-1].shape[1], A).to(dtype)
        with torch.no_grad():
            self.head.weight.copy_(Ws[-1][:A])
            self.head.bias.copy_(bs[-1][:A])
        # the correction on the normalized estimate dn = d_hat / lim:
        # a = a_s - [d_theta / tau_max, 2 d_L / (A P_max)] = a_s - [dn_theta, 2 dn_L]
        Wd = torch.zeros(nq, nq, dtype=f64)
        for j in range(n):
            Wd[2 * j, 2 * j] = -1.0
            Wd[2 * j + 1, 2 * j + 1] = -2.0
        self.register_buffer("Wd", Wd.to(dtype))
        # the safety layer: cap = k_h (theta_L -+ theta) - k_h (v dt + v^2 / (2 a_b))
        # carry_next = [dn_new | obs | a | w | base] gathered into the carry's layout
        off = np.cumsum([0, nq, D, nq, 3, nb])
        idx = list(range(nq))  # d_hat / lim
        idx += [off[1] + xm + k for k in range(5 * n)]  # x_prev: the measured state
        idx += [off[2] + 2 * i for i in range(n)]  # a_tau
        idx += [off[4] + col["one"]]  # valid = 1
        idx += [off[3] + k for k in range(3)]  # w
        self.register_buffer("carry_idx", torch.tensor(idx, dtype=torch.long))

    def config(self) -> dict:
        return {**self.settings, "observer": "endpoint", "student_obs_dim": self.student_obs_dim,
                "carry_dim": self.carry_dim, "carry_layout": carry_layout(self.n),
                "observer_dtype": str(self.dtype).replace("torch.", ""),
                "closed_form": {"monomials": self.n_monomials,
                                "fit_error": self.fit_error}}

    def forward(self, obs: torch.Tensor, carry: torch.Tensor):
        """obs [B, D], carry [B, 8N + 4] -> (action [B, 2N] float32, carry_next [B, 8N + 4])."""
        dt, nq = self.dtype, self.p.nq
        o = obs.to(dt)
        v = torch.cat([o, carry.to(dt)], 1)
        lin = torch.addmm(self.b_lin, v, self.W_lin.t())
        base, ang, L, kdL, tau_aug, dn, wlin, svel = torch.split(lin, self._sizes, 1)
        cs, sn = torch.cos(ang), torch.sin(ang)
        # eq. (1) as plant.integrate._geometry computes it (the crease force against
        # kresling.crease_force in tests/test_robust_graph.py), written for few graph nodes:
        # c = k_c L^2 + c_0 (L scaled by sqrt(k_c) in the Gemm), phi = acos(c) - delta,
        # dphi/dL = k_d L / sin(acos(c)); c is kept off +-1 (|c| <= 0.98 in the length box) so
        # that dphi stays finite for a length outside it (the zero carry's): every column of X0
        # reaches the student's first layer, where a zero weight times inf would be NaN
        c = torch.clamp(L * L + self._c0, -1.0 + 1e-6, 1.0 - 1e-6)
        ac = torch.acos(c)
        dphi = kdL / torch.sin(ac)
        tau_c = torch.clamp(tau_aug, -self.p.tau_max, self.p.tau_max)
        X0 = torch.cat([base, cs, sn, ac, dphi, tau_c, torch.relu(svel)], 1)
        fac = X0.gather(1, self.fac_idx.expand(X0.shape[0], -1))
        V = torch.prod(fac.reshape(-1, self._deg, self._n_monos), 1)
        # [g r / lim (the scaled residual) | the safety caps hi, lo | |p_goal - p_ee|^2]
        r, hi, lo, e2 = torch.split(V @ self.W_r, [nq, nq, nq, 1], 1)
        ok = (r.abs() <= self.jlim).all(1, keepdim=True)  # finite, in range, valid
        if not self._all_active:
            r = r * self.active
        dn_new = torch.clamp(dn + torch.where(ok, r, 0.0), -1.0, 1.0)
        if self.T_i > 0:  # the goal integrator: a reference shift within the gate
            w = torch.where(e2 < self.gate ** 2, torch.clamp(wlin, -self.w_max, self.w_max), 0.0)
        else:
            w = wlin  # the carried shift (zeros), unchanged
        h = torch.addmm(self.b0, X0, self.W0x.t()) + w @ self.W0w.t()
        h = torch.relu(h) if self._relu else torch.tanh(h)
        for m in self.hidden:
            h = m(h)
            h = torch.relu(h) if self._relu else torch.tanh(h)
        a = torch.addmm(torch.tanh(self.head(h)), dn_new, self.Wd.t())  # the correction
        if self.safety:  # the braking barrier on the pitch torques
            a = torch.maximum(torch.minimum(a, hi), lo)
        a = torch.clamp(a, -1.0, 1.0)
        out = torch.cat([dn_new, o, a, w, base], 1).index_select(1, self.carry_idx)
        return a.to(torch.float32), out.to(carry.dtype)
