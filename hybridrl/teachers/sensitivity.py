"""Sensitivity of the two-timescale MPC's first command to the measured slow state.

The outer solve of ``teachers.mpc.TwoTimescaleMPC._outer`` maps the slow state
x_slow = [theta, theta', L, L'] per segment (4N, the order of the QP's states) to the held
commands u_0 = [tau, P_cmd] (2N, q order):

    u_ff                 feedforward (eq. 5 at rest at the target, minus the estimate d_hat;
                         with ``hysteresis_comp`` plus the Bouc-Wen term at the measured L)
    dx_0 = x_slow - x*   (x* = [q_ref, 0])
    d_aff(x_slow)        the crease-force linearization error (``_affine_term``, eq. 2)
    du_0 = QP(dx_0, d_aff, u_lo = u_min - u_ff, u_hi = u_max - u_ff)     (``teachers.qp``)
    u_0 = clip(u_ff + S(q) du_0, [-tau_max, 0], [tau_max, P_max])

where S(q) = 1 except with ``inertia_scaling``, whose joint rows are s_j(q) = M_jj(q) / M_jj(q_lin)
(eq. 5's M at the measured posture over the linearization point's), so that, with the QP's
active set fixed (``StageQP.sensitivity`` gives the QP's part),

    d du_0/dx = dQP/d(dx_0) + dQP/d(d_aff) d d_aff/dx - dQP/d(u_lo, u_hi) d u_ff/dx
    d u_0/dx  = d u_ff/dx + S d du_0/dx + diag(du_0) dS/dx,   zero on the rows where the clip
                binds.

``command_jacobian`` evaluates this for one recorded solve; ``GoalLabeller.label_with_jacobian``
adds the action map's constant scaling.  The non-QP parts (d_aff, u_ff) involve no solve and are
differentiated with torch autograd, batched over states.
"""

from __future__ import annotations

import numpy as np
import torch

from ..plant.dynamics import mass_matrix
from ..plant.kresling import crease_force
from .feedforward import feedforward
from .qp import QPSensitivity


def affine_term_jacobian(mpc, qp, x_slow: np.ndarray, dx0: np.ndarray) -> np.ndarray:
    """d d_aff / d x_slow [B, 4N, 4N] of ``TwoTimescaleMPC._affine_term`` (eq. 2) at B states.

    qp: the env's QP (the hard one, which holds k* and Bd_P); x_slow, dx0: [B, 4N] (rad, rad/s,
    m, m/s per segment).  d_aff = Bd_P (-dF / A) with dF_i = F_c(clip(L_i)) - F_c(L_r,i)
    - k*_i (clip(L_i) - L_r,i): only the columns of the lengths L_i are nonzero,
    Bd_P[:, i] (k*_i - F_c'(L_i)) / A where L_i lies inside (L_min, L_max) (the clip's
    derivative is zero outside) and dF_i is finite (a non-finite dF_i leaves the term out);
    units: (state units per step) per m.
    """
    p, n = mpc.p, mpc.p.n
    x_slow, dx0 = np.atleast_2d(x_slow), np.atleast_2d(dx0)
    L = x_slow[:, 2::4]
    Lm = np.clip(L, p.L_min, p.L_max)
    Lr = L - dx0[:, 2::4]
    with torch.enable_grad():
        Lt = torch.tensor(Lm, dtype=torch.float64, requires_grad=True)
        F = crease_force(p, Lt, torch.zeros_like(Lt))  # elementwise in L
        (dF_dL,) = torch.autograd.grad(F.sum(), Lt)
    with torch.no_grad():
        Lrt = torch.from_numpy(np.ascontiguousarray(Lr, dtype=np.float64))
        F_r = crease_force(p, Lrt, torch.zeros_like(Lrt)).numpy()
    dF = F.detach().numpy() - F_r - qp.k_star * (Lm - Lr)
    inside = (L > p.L_min) & (L < p.L_max) & np.isfinite(dF)
    g = np.where(inside, -(dF_dL.numpy() - qp.k_star) / p.area, 0.0)  # d(-dF_i / A)/dL_i [B, N]
    J = np.zeros((x_slow.shape[0], 4 * n, 4 * n))
    J[:, :, 2::4] = qp.Bd_P[None] * g[:, None, :]
    return J


def feedforward_jacobian(mpc, target: torch.Tensor, x: torch.Tensor) -> np.ndarray:
    """d u_ff / d x_slow [B, 2N, 4N] (q order rows; N m and Pa per slow-state unit).

    target: [B, 2N] the (length-clipped) targets the MPC used, x: [B, 6N].  Zero unless the
    MPC compensates hysteresis, where P_0 depends on the measured lengths through dphi/dL(L)
    (``teachers.feedforward``); d_hat is a constant of the state.
    """
    p, n = mpc.p, mpc.p.n
    B = x.shape[0]
    J = np.zeros((B, 2 * n, 4 * n))
    if not mpc.hysteresis_comp:
        return J
    s = x.detach().to(torch.float64).unflatten(-1, (n, 6))
    tgt = target.detach().to(torch.float64)
    with torch.enable_grad():
        L = s[..., 2].clone().requires_grad_(True)
        tau0, P0 = feedforward(p, tgt, z=s[..., 5], hysteresis_comp=True, L=L)
        u = torch.stack([tau0, P0], -1).flatten(-2)  # [B, 2N], rows independent of each other
        for j in range(2 * n):
            if u[:, j].requires_grad:
                (gj,) = torch.autograd.grad(u[:, j].sum(), L, retain_graph=True, allow_unused=True)
                if gj is not None:
                    J[:, j, 2::4] = gj.numpy()
    return J


def inertia_scale_jacobian(mpc, x_slow: np.ndarray, M_joint: np.ndarray) -> np.ndarray:
    """d s / d x_slow [N, 4N] of the inertia scaling s_j = M_jj(q) / M_jj(q_lin) (eq. 5's M
    diagonal on the joint rows j = 2 i) at one slow state x_slow [4N]; M_joint [N] = M_jj(q_lin)
    (kg m^2).  Only the angle and length columns are nonzero (M depends on q alone)."""
    p, n = mpc.p, mpc.p.n
    xs = np.asarray(x_slow, dtype=np.float64).reshape(n, 4)
    with torch.enable_grad():
        q = torch.tensor(np.stack([xs[:, 0], xs[:, 2]], -1).reshape(-1), dtype=torch.float64,
                         requires_grad=True)
        Mjj = mass_matrix(p, q).diagonal()[0::2]
        rows = [torch.autograd.grad(Mjj[i], q, retain_graph=i + 1 < n)[0] for i in range(n)]
    dq = torch.stack(rows).numpy() / np.asarray(M_joint)[:, None]  # [N, 2N] in q order
    J = np.zeros((n, 4 * n))
    J[:, 0::4], J[:, 2::4] = dq[:, 0::2], dq[:, 1::2]
    return J


def command_jacobian(mpc, rec: dict, J_ff: np.ndarray, J_aff: np.ndarray | None,
                     cache: dict | None = None) -> tuple[np.ndarray, QPSensitivity]:
    """d u_0 / d x_slow [2N, 4N] of one outer solve, u_0 = [tau_i, P_cmd,i] in q order (N m and
    Pa per rad, rad/s, m, m/s), with the QP's ``QPSensitivity``.

    rec: the solve's entry of ``TwoTimescaleMPC.record`` (keys qp, sol used); J_ff [2N, 4N]:
    its row of ``feedforward_jacobian``; J_aff [4N, 4N]: its ``affine_term_jacobian`` (None
    without the affine correction); cache: ``StageQP.sensitivity``'s, for rec's QP.  Rows
    whose command the clip at the actuator limits cuts are zero; NaN everywhere when the
    sensitivity is not ok.
    """
    p, n = mpc.p, mpc.p.n
    qp, sol = rec["qp"], rec["sol"]
    if not sol.ok:
        raise ValueError(f"the solve failed ({sol.status!r}): no sensitivity")
    sens = qp.sensitivity(sol, d_dx0=np.eye(4 * n), d_daff=J_aff, d_ulo=-J_ff, d_uhi=-J_ff,
                          cache=cache)
    du0, J_du = sol.du[0], sens.du0
    scale = sol.extra.get("inertia_scale")
    if scale is not None:  # u_0 = u_ff + S(q) du_0 on the joint rows (``inertia_scaling``)
        x_slow = sol.extra["x_star"] + rec["dx0"]
        J_du = J_du.copy()
        J_du[0::2] = scale[:, None] * J_du[0::2] + du0[0::2, None] * inertia_scale_jacobian(
            mpc, x_slow, sol.extra["M_joint"])
        du0 = du0.copy()
        du0[0::2] *= scale
    J = J_ff + J_du
    u0 = sol.extra["u_ff"] + du0
    lo = np.tile([-p.tau_max, 0.0], n)
    hi = np.tile([p.tau_max, p.P_max], n)
    J[(u0 < lo) | (u0 > hi)] = 0.0  # u_0 = clip(u_ff + du_0): the clipped rows are constant
    return J, sens
