"""LQR on the slow model about the reference equilibrium, dense or decoupled gain.

Design (paper, "Controller suite"; weights from "Two-timescale MPC"):

* **Model.** The two-timescale slow model of ``plant.linearize.linearize_slow``: state
  x_s = [theta_i, theta_i', L_i, L_i'] (4N), input [tau_i, P_cmd_i] (2N), the pressure taken equal
  to its command.  The LQR commands P_cmd and the inner feedback-linearizing loop
  (``FeedbackLinearizingLoop``, lambda_P = 50 1/s; any loop of ``pressure.py`` can be given)
  turns it into valve flow.  We chose this over an LQR on the full model with mdot as input
  because the full model's fast pressure mode (~430 rad/s, paper) makes the discrete problem
  badly conditioned, and because it gives the MPC and the LQR the same model and weights.  The
  paper's "pressure entry" of the LQR's diagonal weights therefore has no state to weigh here:
  the slow model has no pressure state (the entry is dropped, as the MPC drops it).
* **Weights.** Q = diag([5e4, 500, 1e5, 100] per segment) on x_s, R = diag([500, 1e-4] per
  segment) on [tau, P_cmd], in SI units (rad, m, N m, Pa).  With P in Pa the bellows gains are
  small (a few kPa/m against a passive crease stiffness near 1 MPa/m): the bellows are held by
  the feedforward and the crease spring, and the feedback mostly damps them.
* **Linearization.** ``linearize_slow_fd``: the slow model of ``plant.linearize.linearize_slow``
  differentiated by batched central differences (same matrices to ~1e-7, much faster).
* **Discretization.** Zero-order hold at dt = 5 ms (``plant.linearize.discretize``), discrete
  Riccati equation by ``scipy.linalg.solve_discrete_are``; K = (R + B'XB)^-1 B'XA.
* **Decoupled gain.** ``decoupled=True`` keeps only the segment-diagonal blocks of the
  continuous linearization (A_s,ii [4x4], B_s,ii [4x2]: the cross-segment blocks zeroed),
  discretizes each and solves N per-segment Riccati equations; the gain is block diagonal
  (exactly zero off the blocks).  This equals one Riccati solution on the block-zeroed model.
* **Control law.** u = u_0(q_d) - d_hat - K (x_s - x_s,d), with u_0 = [tau_0, P_0] the gravity and
  elastic holding inputs at q_d (``feedforward``), optional hysteresis compensation, optional
  disturbance estimate d_hat (``estimator``), x_s,d = [q_d, q_d'] where q_d' is the finite
  difference of successive targets (zero on the first step and across jumps).
* **Re-linearization.** A gain is computed per reference and cached; the cache key is the
  reference rounded to ``lin_quantum`` = (0.05 rad, 2 mm), so a ramp re-linearizes every few
  centimetres/degrees instead of every step (one linearization + Riccati costs ~40 ms).
* **Batch one.**  One float64 CPU rollout runs on Python floats (``commands_floats``, see
  ``PressureCommanding``), the holding inputs and the gain's rows kept while the target is
  unchanged; ``fast=False`` keeps the torch path.
"""

from __future__ import annotations

import operator

import numpy as np
import scipy.linalg
import torch

from ..plant.dynamics import derivative, split_state
from ..plant.linearize import discretize, holding_inputs, slow_state_indices
from ..plant.params import ArmParams
from .estimator import DisturbanceEstimator
from .feedforward import feedforward, hysteresis_pressure
from .pressure import PressureCommanding, resolve_pressure_loop
from .state import Kept, floats

Q_SLOW = (5e4, 500.0, 1e5, 100.0)  # per segment on [theta, theta', L, L'] (paper)
R_SLOW = (500.0, 1e-4)  # per segment on [tau, P_cmd] (paper)


def dlqr(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Discrete LQR: X = DARE(Ad, Bd, Q, R), K = (R + B'XB)^-1 B'XA.  Returns (K [m, n], X [n, n])."""
    X = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ X @ Bd, Bd.T @ X @ Ad)
    return K, X


def segment_block_mask(n: int, rows_per: int, cols_per: int) -> np.ndarray:
    """Boolean [n rows_per, n cols_per] mask, True on the segment-diagonal blocks."""
    return np.kron(np.eye(n, dtype=bool), np.ones((rows_per, cols_per), dtype=bool))


def linearize_slow_fd(p: ArmParams, q: torch.Tensor, h: float = 1e-6):
    """Central-difference (A_s, B_s) of the slow model at the equilibrium q [2N].

    Same model as ``plant.linearize.linearize_slow`` (z = 0, P = P_cmd, input [tau, P_cmd]) but
    with all 2 (6N) perturbed points evaluated in one batched call of ``derivative`` (about 20x
    faster than the jacfwd version on the CPU; agreement ~1e-7 relative, tests).  The
    perturbation is h scaled per coordinate (h on rad, m and their rates, h * 1e4 on N m and Pa).
    Returns (A_s [4N, 4N], B_s [4N, 2N]) float64.
    """
    n = p.n
    q = q.detach().to(torch.float64).cpu()
    tau0, P0 = holding_inputs(p, q)
    xs = torch.stack([q[0::2], torch.zeros(n, dtype=torch.float64), q[1::2],
                      torch.zeros(n, dtype=torch.float64)], -1).reshape(-1)
    us = torch.stack([tau0, P0], -1).reshape(-1)
    w = torch.cat([xs, us])
    nw = w.numel()
    scale = torch.cat([torch.full((4 * n,), h, dtype=torch.float64),
                       torch.full((2 * n,), h * 1e4, dtype=torch.float64)])
    E = torch.diag(scale)
    W = torch.cat([w + E, w - E])  # [2 nw, nw]
    s = W[:, :4 * n].reshape(-1, n, 4)
    uu = W[:, 4 * n:].reshape(-1, n, 2)
    x = torch.stack([s[..., 0], s[..., 1], s[..., 2], s[..., 3], uu[..., 1],
                     torch.zeros_like(uu[..., 1])], -1).reshape(-1, 6 * n)
    u = torch.stack([uu[..., 0], torch.zeros_like(uu[..., 0])], -1).reshape(-1, 2 * n)
    f = derivative(p, x, u).reshape(-1, n, 6)[..., :4].reshape(-1, 4 * n)
    J = ((f[:nw] - f[nw:]) / (2 * scale.unsqueeze(-1))).T  # [4N, nw]
    return J[:, :4 * n].contiguous(), J[:, 4 * n:].contiguous()


def slow_lqr_gain(p: ArmParams, q_ref: torch.Tensor, decoupled: bool = False,
                  Q=Q_SLOW, R=R_SLOW, dt: float = 0.005) -> np.ndarray:
    """Gain K [2N, 4N] of the slow model linearized at q_ref [2N] (float64 numpy)."""
    A, B = linearize_slow_fd(p, q_ref)
    Qv = np.asarray(Q, float)
    Rv = np.asarray(R, float)
    if not decoupled:
        Ad, Bd = discretize(A, B, dt)
        K, _ = dlqr(Ad.numpy(), Bd.numpy(), np.diag(np.tile(Qv, p.n)), np.diag(np.tile(Rv, p.n)))
        return K
    K = np.zeros((2 * p.n, 4 * p.n))
    for i in range(p.n):  # per-segment Riccati on the diagonal blocks of the linearization
        Ai = A[4 * i:4 * i + 4, 4 * i:4 * i + 4]
        Bi = B[4 * i:4 * i + 4, 2 * i:2 * i + 2]
        Ad, Bd = discretize(Ai, Bi, dt)
        K[2 * i:2 * i + 2, 4 * i:4 * i + 4], _ = dlqr(Ad.numpy(), Bd.numpy(), np.diag(Qv),
                                                      np.diag(Rv))
    return K


def reference_velocity(prev: torch.Tensor | None, target: torch.Tensor, dt: float,
                       max_rate=(8.0, 0.2)) -> torch.Tensor:
    """Finite-difference q_d' [B, 2N]; zero where there is no previous target or it jumped.

    A jump is a change faster than ``max_rate`` (rad/s, m/s): a step target, not a trajectory.
    Lists of 2N floats (one rollout, the batch-1 path) give a list.
    """
    if isinstance(target, list):
        if prev is None or len(prev) != len(target):
            return [0.0] * len(target)
        v = [(t - t_prev) / dt for t, t_prev in zip(target, prev)]
        lim = max_rate * (len(target) // 2)
        return [0.0 if abs(v_i) > lim_i else v_i for v_i, lim_i in zip(v, lim)]
    if prev is None or prev.shape != target.shape:
        return torch.zeros_like(target)
    v = (target - prev) / dt
    lim = torch.tensor(list(max_rate) * (target.shape[-1] // 2), dtype=v.dtype, device=v.device)
    return torch.where(v.abs() > lim, torch.zeros_like(v), v)


def make_estimator(p: ArmParams, estimator, dt: float):
    """None/False -> disabled estimator; True -> default gains; an object is used as is."""
    if estimator is None or estimator is False:
        return DisturbanceEstimator(p, enabled=False, dt=dt)
    if estimator is True:
        return DisturbanceEstimator(p, dt=dt)
    return estimator


class LQR(PressureCommanding):
    """Full-state LQR on the slow model (see module docstring).  Batched over B.

    p_model: the controller's (nominal) model.  pressure_loop: "modeled" | "naive_pi" | "ideal"
    or a loop object.  estimator: bool or a ``DisturbanceEstimator``.  decoupled: block-diagonal
    gain.  hysteresis_comp: add the Bouc-Wen crease torque to the pressure feedforward.
    fast: run single float64 CPU rollouts on Python floats (``PressureCommanding``).
    """

    _prev_target = Kept()  # [B, 2N] (a list of floats on the batch-1 path: ``state``)

    def __init__(self, p_model: ArmParams, pressure_loop="modeled", estimator=None,
                 hysteresis_comp: bool = False, decoupled: bool = False, Q=Q_SLOW, R=R_SLOW,
                 dt: float = 0.005, lin_quantum=(0.05, 0.002), fast: bool = True):
        self.p = p_model
        self.pressure_loop = resolve_pressure_loop(pressure_loop)
        self.estimator = make_estimator(p_model, estimator, dt)
        self.hysteresis_comp = bool(hysteresis_comp)
        self.decoupled = bool(decoupled)
        self.Q, self.R, self.dt = tuple(Q), tuple(R), float(dt)
        self.lin_quantum = np.array(list(lin_quantum) * p_model.n, float)
        self._gains: dict = {}
        self._slow = slow_state_indices(p_model)
        self._at = None  # commands_floats: (target, tau_0, P_0 at z = 0, rows of K), last target
        self._K_rows: dict = {}  # commands_floats: the gains as lists of rows, same keys
        self.fast = bool(fast)
        self.name = "LQR (decoupled gain)" if decoupled else "LQR"
        self.reset(1)

    def reset(self, batch: int) -> None:
        self.pressure_loop.reset(batch)
        self.estimator.reset(batch)
        self._prev_target = None
        self.last_tau = self.last_P_cmd = None

    def gain(self, q_ref: torch.Tensor) -> np.ndarray:
        """Cached K [2N, 4N] for one reference q_ref [2N] (rounded to ``lin_quantum``)."""
        key = tuple(np.round(q_ref.detach().cpu().double().numpy() / self.lin_quantum).astype(int))
        if key not in self._gains:
            q0 = torch.tensor(np.asarray(key) * self.lin_quantum, dtype=torch.float64)
            self._gains[key] = slow_lqr_gain(self.p, q0, self.decoupled, self.Q, self.R, self.dt)
        return self._gains[key]

    def commands(self, x: torch.Tensor, target: torch.Tensor):
        p = self.p
        q, qd, P, z = split_state(p, x)
        qd_ref = reference_velocity(self._prev_target, target, self.dt)
        self._prev_target = target.clone()
        d = self.estimator.update(q, target)
        tau0, P0 = feedforward(p, target, z, self.hysteresis_comp, L=q[..., 1::2])
        tau0 = tau0 - d[..., 0::2]
        P0 = P0 - d[..., 1::2] / p.area
        xs = x[..., self._slow]
        xs_ref = torch.stack([target[..., 0::2], qd_ref[..., 0::2], target[..., 1::2],
                              qd_ref[..., 1::2]], -1).flatten(-2)
        K = torch.stack([torch.from_numpy(self.gain(t)) for t in target]).to(x.dtype)
        du = -(K @ (xs - xs_ref).unsqueeze(-1)).squeeze(-1)
        return tau0 + du[..., 0::2], P0 + du[..., 1::2]

    def commands_floats(self, x: list, target: list):
        """``commands`` for one rollout on Python floats (x: 6N, target: 2N; the batch-1 path of
        ``PressureCommanding``): the same law, u = u_0(q_d) - d_hat - K (x_s - x_s,d).  The
        holding part of u_0 and the rows of K are kept while the target is unchanged."""
        p = self.p
        q, qd, P, z = split_state(p, x)
        qd_ref = reference_velocity(floats(self, "_prev_target"), target, self.dt)
        self._prev_target = target
        d = self.estimator.update(q, target)
        if self._at is None or self._at[0] != target:
            # the gain's key as in ``gain`` (round is numpy's round half to even)
            key = tuple(round(t / s) for t, s in zip(target, self.lin_quantum.tolist()))
            if key not in self._K_rows:
                self._K_rows[key] = self.gain(torch.tensor(target, dtype=torch.float64)).tolist()
            self._at = (target, *holding_inputs(p, target), self._K_rows[key])
        _, tau0, P0, K = self._at
        if self.hysteresis_comp:  # u_0 of ``feedforward`` at the plant's z and L
            P0 = [P0_i + hysteresis_pressure(p, z_i, L) for P0_i, z_i, L in zip(P0, z, q[1::2])]
        tau0 = [t - d_i for t, d_i in zip(tau0, d[0::2])]
        P0 = [P0_i - d_i / p.area for P0_i, d_i in zip(P0, d[1::2])]
        xs = [x[k] for k in self._slow]
        xs_ref = [v for k in range(0, p.nq, 2)  # [theta_d, theta_d', L_d, L_d'] per segment
                  for v in (target[k], qd_ref[k], target[k + 1], qd_ref[k + 1])]
        dxs = [a - b for a, b in zip(xs, xs_ref)]
        du = [-sum(map(operator.mul, K_row, dxs)) for K_row in K]
        return [t + du_i for t, du_i in zip(tau0, du[0::2])], \
            [P0_i + du_i for P0_i, du_i in zip(P0, du[1::2])]
