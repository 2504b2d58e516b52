"""Model-based generalized disturbance observer (offset-free MPC; not in the paper's nominal MPC).

The paper's nominal controllers carry no integral action ("Disturbance estimator"); a constant
unmodelled tip load then leaves the pitch joint where the MPC's proportional stiffness balances
it (docs/model.md, "Payload rejection").  This observer estimates that load from the motion the
controller's own nominal model does not explain, and the controller subtracts it from its
feedforward exactly as it subtracts the paper's estimate d_hat (``tau_0 - d_hat``): the input-
disturbance model of offset-free MPC, whose steady-state target is then u_ss = u_ff - d_hat.

Eq. (5) with an unknown generalized force tau_ext on the right-hand side,

    M(q) q'' + C(q, q') q' + G(q) + F_elastic + B_damp q' = tau_gen + tau_ext,

is integrated by the controller's nominal model over one control step from the previous
measured state x_{k-1} with the input u_{k-1} the controller applied and the current estimate
(``plant.integrate.step``, the plant's own scheme; the estimate enters on the joints through the
torque input and on the bellows as the pressure A^-1 d_hat_L that exerts it, eq. 5's A_i P_i).
The velocity the model predicts, q'_pred, misses the measured q'_k by about
dt M^-1 (tau_ext - d_hat), so

    r_k     = M(q_k) (q'_k - q'_pred,k) / dt  (+ the part of tau + d_hat that the plant's torque
                                                saturation at tau_max cut off, to first order)
    d_hat_k = d_hat_{k-1} + (dt / T_o) r_k      (a first-order filter of tau_ext, T_o)

on the chosen channels (default "all": joints and bellows; "joints" leaves the bellows' load
unestimated, and through the coupled gain the MPC then overcompensates the pitch by about
0.06 rad at 0.25 kg).  Because the estimate is inside the prediction, r vanishes exactly at the
true constant load (a plain one-step residual would read about half the bellows' load, through
their crease and air-spring modes within the step, and leak it into the joint rows through M).
d_hat estimates tau_ext itself, so tau_0 - d_hat cancels it (the paper's estimator's sign).
Because the prediction is the controller's own model, the observer reads zero (to float rounding
of the plant state) whenever the plant *is* the nominal model: it leaves the nominal closed loop
as it is and acts only on model error (payload, mass scale).

Time constants: T_o = 10 ms on the joints, T_o_bellows = 50 ms on the bellows (defaults; None
gives the bellows the joints' T_o).  The joints' filter must be fast: the observer also sees the
payload's inertial and Coriolis reaction during the teacher's saturated swings (|tau| = tau_max),
and a slow filter compensates it too late for the pitch to stop inside its collision margin; with
one T_o on every channel, on the 200 goals of seed 1000 at 0.25 kg (N = 2,
docs/payload_stiffness_n2.json) T_o = 100 / 20 / 10 / 5 ms settled 84.5 / 96.0 / 97.5 / 97.0 %
with 13.5 / 2.0 / 0.0 / 0.5 % collisions.  The bellows' filter must be slower: at N = 3 with
masses x1.4, 10 ms on the bellows left a slow (about 0.7 Hz) oscillation about the goal between
the length estimate and the MPC's length loop on 7 of 100 goals (seed 1000: 93 % settled); 50 ms
settles all 100 and keeps 97.0 % (0.5 % collisions) at N = 2, 0.25 kg (docs/results.md,
section 6).

Guards: an env whose previous state or input is unknown (first call after ``reset``), or whose
raw estimate is not finite or exceeds ``jump_limit`` (a state that jumped: a diverged plant step
held by the env, a new episode), skips the update; d_hat is clipped to +-tau_max on joint
channels (a load beyond the actuator cannot be rejected) and +-A P_max on bellows channels.
"""

from __future__ import annotations

from functools import partial

import torch

from ..plant.dynamics import mass_matrix
from ..plant.integrate import step as plant_step
from ..plant.params import ArmParams

CHANNELS = ("joints", "all")


def observer_update(p: ArmParams, d_hat, x_prev, u_prev, x, mask, gain, lim, jump_limit: float,
                    dt: float, step_fn):
    """One update of the observer (module docstring), as a pure function of tensors.

    d_hat: [B, 2N] estimate, x_prev: [B, 6N] state of the previous call, u_prev: [B, 2N] input
    applied since, x: [B, 6N] measured state now; mask, gain, lim: [2N] (channels, dt / T_o,
    limits); step_fn(x, u) -> x': the nominal model's step.  Returns the new d_hat [B, 2N].
    ``DisturbanceObserver`` and the exported robust policy (``hybridrl.robust``) both call it.
    """
    # the prediction carries the current estimate (joints: added to the torque input;
    # bellows: as the pressure A^-1 d_hat_L that exerts it, eq. 5's A_i P_i), so that
    # the residual is the estimate's error and vanishes at the true constant load: a
    # plain one-step residual is biased (about half the load on the bellows, through
    # their crease and air-spring modes, and the channels leak into one another through
    # M).  The plant saturates the torque input at tau_max (``plant.integrate.step``)
    # where a load does not: the part of tau + d_hat beyond the limit is added back to
    # the residual to first order, so the estimate does not wind up at the limit
    d = d_hat * mask
    x0 = x_prev.clone()
    x0[:, 4::6] += d[:, 1::2] / p.area
    u0 = u_prev.clone()
    tau_aug = u0[:, 0::2] + d[:, 0::2]
    u0[:, 0::2] = tau_aug.clamp(-p.tau_max, p.tau_max)
    x_pred = step_fn(x0, u0)
    s, sp = x.unflatten(-1, (p.n, 6)), x_pred.unflatten(-1, (p.n, 6))
    qd = torch.stack([s[..., 1], s[..., 3]], -1).flatten(-2)       # measured q'_k
    qd_pred = torch.stack([sp[..., 1], sp[..., 3]], -1).flatten(-2)  # nominal model's
    q = torch.stack([s[..., 0], s[..., 2]], -1).flatten(-2)
    M = mass_matrix(p, q)  # eq. (5)
    r = (M @ (qd - qd_pred).unsqueeze(-1)).squeeze(-1) / dt
    corr = torch.stack([tau_aug - u0[:, 0::2], torch.zeros_like(tau_aug)], -1).flatten(-2)
    r = r + corr  # the saturated part, on the joint channels (no in-place write: exportable)
    innov = r * mask  # tau_ext - d_hat to first order
    ok = torch.isfinite(r).all(-1) & (r.abs() <= jump_limit * lim).all(-1)
    step = gain * torch.where(ok.unsqueeze(-1), innov, torch.zeros_like(innov))
    d = d_hat + step
    return torch.maximum(torch.minimum(d, lim), -lim)


class DisturbanceObserver:
    """Generalized disturbance observer on the nominal model ``p`` (module docstring).

    ``update(x, u_prev)`` at every control step with the measured plant state x [B, 6N] and the
    input u [B, 2N] = [tau_i, mdot_i] applied over the previous step (None on the first call):
    returns d_hat [B, 2N] (q order; N m on joints, N on bellows), which the controller subtracts
    from its feedforward.
    """

    def __init__(self, p: ArmParams, T_o: float = 0.01, channels: str = "all",
                 dt: float | None = None, jump_limit: float = 20.0,
                 T_o_bellows: float | None = 0.05):
        T_L = T_o if T_o_bellows is None else T_o_bellows
        if not (T_o > 0 and T_L > 0):
            raise ValueError(f"T_o={T_o!r} and T_o_bellows={T_o_bellows!r} must be > 0 s")
        if channels not in CHANNELS:
            raise ValueError(f"channels={channels!r}; allowed: {CHANNELS}")
        self.p = p
        self.dt = float(p.dt if dt is None else dt)
        if not (self.dt > 0):
            raise ValueError(f"dt={dt!r} must be > 0 s")
        if not (min(T_o, T_L) >= self.dt):
            raise ValueError(f"T_o={T_o!r} and T_o_bellows={T_L!r} s must be >= dt={self.dt} s "
                             f"(the filter's step)")
        self.T_o, self.T_o_bellows, self.channels = float(T_o), float(T_L), channels
        if not (jump_limit > 0):
            raise ValueError(f"jump_limit={jump_limit!r} must be > 0 (multiples of the limits)")
        self.jump_limit = float(jump_limit)
        n = p.n
        mask = torch.zeros(p.nq, dtype=torch.float64)
        mask[0::2] = 1.0  # joints
        if channels == "all":
            mask[1::2] = 1.0
        self._mask = mask
        # per channel: the filter gain dt / T_o (joints, bellows) and the largest admissible
        # estimate (actuator limits)
        self._gain = torch.tensor([self.dt / self.T_o, self.dt / self.T_o_bellows] * n,
                                  dtype=torch.float64)
        lim = torch.tensor([p.tau_max, p.area * p.P_max] * n, dtype=torch.float64)
        self._lim = lim
        self._d = None
        self._x_prev = None

    def reset(self, batch: int) -> None:
        self._batch = int(batch)
        self._d = torch.zeros(self._batch, self.p.nq, dtype=torch.float64)
        self._x_prev = None

    @property
    def value(self):
        """The current estimate d_hat [B, 2N] (zeros after ``reset``)."""
        return self._d

    def update(self, x: torch.Tensor, u_prev: torch.Tensor | None) -> torch.Tensor:
        """x: [B, 6N] measured state, u_prev: [B, 2N] input applied since the previous call's
        state (None: unknown) -> d_hat [B, 2N] (float64)."""
        p = self.p
        if x.dim() != 2 or x.shape[-1] != p.nx:
            raise ValueError(f"x must be [B, {p.nx}], got {tuple(x.shape)}")
        if self._d is None or self._d.shape[0] != x.shape[0]:
            self.reset(x.shape[0])
        xd = x.detach().to(torch.float64)
        if self._x_prev is not None and u_prev is not None:
            self._d = observer_update(p, self._d, self._x_prev, u_prev.detach().to(torch.float64),
                                      xd, self._mask, self._gain, self._lim, self.jump_limit,
                                      self.dt, partial(plant_step, p))
        self._x_prev = xd.clone()
        return self._d
