"""The shared integral-action disturbance estimator (paper, "Disturbance estimator").

    d_hat' = K_I (q - q_d),   K_I = diag(K_theta, K_L) per segment (5 and 5000 in the paper),

integrated with forward Euler at the control step dt.  d_hat [B, 2N] (q order; N m on joints, N
on bellows) estimates an additive generalized disturbance, and the controllers subtract it from
their feedforward: tau_0 - d_hat_theta and P_0 - d_hat_L / A.

Sign.  The paper writes d_hat' = -K_I e with e = [theta - theta_d, L - L_d] and subtracts d_hat
from the feedforward.  Taken literally the two minus signs make positive feedback on the error
(a sag L < L_d would *lower* the pressure), which is destabilizing.  We implement the consistent
reading: e = q_d - q in the paper's formula, i.e. d_hat' = K_I (q - q_d) here, so a sag drives
d_hat_L negative and raises the pressure feedforward, and a constant payload offset is removed in
closed loop (tests/test_pressure_estimator.py).  Under full-state measurement the offset-free
disturbance observer reduces to this integrator.
"""

from __future__ import annotations

import torch

from ..plant.params import ArmParams
from .state import Kept, floats


class DisturbanceEstimator:
    """Integral-action estimator; ``update`` returns the current d_hat [B, 2N] (zeros if disabled)."""

    _d = Kept()  # d_hat: a tensor, or a list on the batch-1 path (``state``)

    def __init__(self, p: ArmParams, K_theta: float = 5.0, K_L: float = 5000.0,
                 enabled: bool = True, dt: float = 0.005):
        if not (K_theta >= 0 and K_L >= 0 and dt > 0):
            raise ValueError(f"need K_theta >= 0, K_L >= 0, dt > 0; got {K_theta!r}, {K_L!r}, {dt!r}")
        self.p, self.enabled, self.dt = p, bool(enabled), float(dt)
        self.K_theta, self.K_L = float(K_theta), float(K_L)
        self._K = torch.tensor([K_theta, K_L] * p.n, dtype=torch.float64)
        self._K_floats = self._K.tolist()
        self._d = None

    def reset(self, batch: int) -> None:
        self._d = None
        self._batch = int(batch)

    @property
    def value(self):
        """The current estimate d_hat [B, 2N], or None before the first update."""
        return self._d

    def update(self, q: torch.Tensor, q_d: torch.Tensor) -> torch.Tensor:
        """q, q_d: [B, 2N] -> d_hat [B, 2N] after one step d_hat += dt K_I (q - q_d).

        Lists of 2N floats (one rollout, the controllers' batch-1 path) give a list."""
        if isinstance(q, list):
            if len(q) != self.p.nq or len(q_d) != self.p.nq:
                raise ValueError(f"q and q_d need 2N = {self.p.nq} floats, got {len(q)} and "
                                 f"{len(q_d)}")
            d = floats(self, "_d")
            if d is None or len(d) != len(q):
                d = [0.0] * len(q)
            if self.enabled:
                d = [d_i + self.dt * K * (q_i - qd_i)
                     for d_i, K, q_i, qd_i in zip(d, self._K_floats, q, q_d)]
            self._d = d
            return d
        if q.shape[-1] != self.p.nq or q_d.shape[-1] != self.p.nq:
            raise ValueError(f"q and q_d need last dimension 2N = {self.p.nq}, got "
                             f"{q.shape[-1]} and {q_d.shape[-1]}")
        if self._d is None or self._d.shape != torch.broadcast_shapes(q.shape, q_d.shape):
            self._d = torch.zeros(torch.broadcast_shapes(q.shape, q_d.shape), dtype=q.dtype,
                                  device=q.device)
        if not self.enabled:
            return self._d
        K = self._K.to(dtype=q.dtype, device=q.device)
        self._d = self._d + self.dt * K * (q - q_d)
        return self._d
