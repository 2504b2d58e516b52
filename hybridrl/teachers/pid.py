"""Decoupled PID: one loop per DOF, no model (paper, "Controller suite").

Per joint (theta -> tau) and per bellows (L -> P_cmd, with an inner pressure PI loop
``NaivePILoop`` P -> mdot under it by default):

    tau_i   = kp_th e_i + ki_th I_i + kd_th (theta_d,i' - theta_i'),      e_i = theta_d,i - theta_i
    P_cmd,i = kp_L e_L,i + ki_L I_L,i + kd_L (L_d,i' - L_i'),              e_L,i = L_d,i - L_i

Gravity and the crease spring are not modelled: the integral terms carry the holding torques and
pressures.  The bellows integrators start bumpless, at the value that makes the first P_cmd equal
the measured pressure (a PID switched on at rest holds where it is); the joint integrators start
at zero.  Reference rates q_d' are finite differences of successive targets (as in the LQR).

Anti-windup (both loops): conditional integration -- while a channel's output would pass its
limit (|tau| <= tau_max, 0 <= P_cmd <= P_max) with the error pushing further out, its integrator
advances only up to the value that puts the output on the limit and is otherwise frozen -- and
the integral term alone is clipped to the output range.

Optional, as for LQR/MPC: ``estimator`` (its d_hat is subtracted from tau and A P_cmd) and
``hysteresis_comp`` (adds (1 - alpha) K_phi z dphi/dL / A to P_cmd, eqs. 1-2).

Gains may be floats or tensors broadcastable to [B, N] (one gain set per rollout), which is how
``tune_pid`` searches a grid in one batched rollout.  One rollout with one gain set runs on
Python floats (``commands_floats``, see ``PressureCommanding``; ``fast=False`` keeps torch).
``PID_GAINS`` holds the tuned defaults; how they were found is recorded in ``PID_TUNING`` and
``docs/results_tracking.md``.
"""

from __future__ import annotations

import itertools

import torch

from ..plant.arrays import clip, xp
from ..plant.dynamics import split_state
from ..plant.params import ArmParams
from .feedforward import hysteresis_pressure
from .lqr import make_estimator, reference_velocity
from .pressure import NaivePILoop, PressureCommanding, resolve_pressure_loop
from .state import Kept, floats

# Tuned by ``tune_pid`` (coordinate grid search, N = 3, single-target benchmark, nominal plant;
# see PID_TUNING).  Units: kp_th N m/rad, ki_th N m/(rad s), kd_th N m s/rad, kp_L Pa/m,
# ki_L Pa/(m s), kd_L Pa s/m.
PID_GAINS = {"kp_th": (3.0, 10.0, 3.0), "ki_th": (1.0, 5.0, 5.0), "kd_th": (0.03, 0.01, 0.03),
             "kp_L": (1e6, 1e6, 1e6), "ki_L": (1e8, 1e8, 1e8), "kd_L": (1e4, 1e4, 1e4)}
TUNE_BASE = {"kp_th": 2.0, "ki_th": 2.0, "kd_th": 0.02, "kp_L": 1e6, "ki_L": 1e7, "kd_L": 1e3}
PID_TUNING = """\
Procedure (re-run: python scripts/experiments/rq3_tracking.py tune_pid=true overwrite=true): tune_pid on the
single-target benchmark at N = 3, nominal plant, deterministic (no noise, no seed needed), the
full 500 steps, starting from kp_th = 2, ki_th = 2, kd_th = 0.02, kp_L = 1e6, ki_L = 1e7,
kd_L = 1e3.  Stage 1 (joints): kp_th in {1, 3, 10, 30} x kd_th in {0.003, 0.01, 0.03, 0.1} x
ki_th in {1, 5, 20, 60}, 64 candidates, each joint keeps the candidate minimizing its own RMS
error.  Stage 2 (bellows): kp_L in {3e5, 1e6, 3e6} x ki_L in {1e7, 3e7, 1e8} x kd_L in
{1e3, 3e3, 1e4}, each bellows by its own RMS error.  Stage 3 repeats stage 1 (it chose the same
gains).  Confirmation: RMS theta = (0.0028, 0.0216, 0.0011) rad, RMS L = (0.080, 0.028, 0.016)
mm.  ki_L and kd_L ended on the grid's upper edge (the bellows error is already below 0.1 mm).
The yaw-3 joint's tiny inertia (M_33 ~ 1.7e-4 kg m^2) bounds kd_th: kd dt / M > 2 is unstable
at the 5 ms step, which is why one shared gain set could not be used.  Gains for N != 3 cycle
the N = 3 per-segment values (untuned)."""


class DecoupledPID(PressureCommanding):
    """Decoupled PID with anti-windup (module docstring).  Batched over B."""

    I_th = Kept()  # integrators [B, N] (a list of floats on the batch-1 path: ``state``)
    I_L = Kept()
    _prev_target = Kept()

    def __init__(self, p_model: ArmParams, gains: dict | None = None, pressure_loop=None,
                 estimator=None, hysteresis_comp: bool = False, dt: float = 0.005,
                 fast: bool = True):
        self.p = p_model
        g = {k: tuple(_per_dof(v, p_model.n)) for k, v in PID_GAINS.items()}
        if gains:
            unknown = set(gains) - set(g)
            if unknown:
                raise ValueError(f"unknown PID gains {sorted(unknown)}; allowed: {sorted(g)}")
            g.update(gains)
        self.gains = g
        self.pressure_loop = NaivePILoop(dt=dt) if pressure_loop is None else \
            resolve_pressure_loop(pressure_loop)
        self.estimator = make_estimator(p_model, estimator, dt)
        self.hysteresis_comp = bool(hysteresis_comp)
        self.dt = float(dt)
        self.fast = bool(fast)
        self.name = "PID (decoupled)"
        self.reset(1)

    def reset(self, batch: int) -> None:
        self.pressure_loop.reset(batch)
        self.estimator.reset(batch)
        self.I_th = self.I_L = None
        self._prev_target = None
        self.last_tau = self.last_P_cmd = None
        self._seg_gains = None  # per segment for commands_floats, read at its first call

    def _g(self, name, like):
        """Gain as a tensor broadcastable to [B, N] (floats, per-DOF tuples or [B, N] tensors)."""
        v = self.gains[name]
        if isinstance(v, (list, tuple)):
            v = _per_dof(v, self.p.n)
        return torch.as_tensor(v, dtype=like.dtype, device=like.device)

    @staticmethod
    def _integrate(I, e, ki, pd, lo, hi, dt):
        """Conditional integration: where the output would pass a limit with e pushing outward,
        the integrator advances only up to the value that puts the output on the limit (and never
        moves backwards); elsewhere it integrates e.  The integral term is clipped to [lo, hi]."""
        X = xp(e)  # torch, or Python floats on the batch-1 path
        I_new = I + dt * e
        ki_safe = X.where(ki > 0, ki, X.ones_like(ki))
        I_new = X.where(ki > 0, clip(I_new, lo / ki_safe, hi / ki_safe), I_new)
        u_try = pd + ki * I_new
        up = (u_try > hi) & (e > 0)
        down = (u_try < lo) & (e < 0)
        I_up = X.minimum(X.maximum((hi - pd) / ki_safe, I), I_new)
        I_dn = X.maximum(X.minimum((lo - pd) / ki_safe, I), I_new)
        return X.where(up, I_up, X.where(down, I_dn, I_new))

    @staticmethod
    def _bumpless(P, e_L, de_L, kpL, kiL, kdL):
        """Bellows integrator at the start: the value that makes the first P_cmd equal P."""
        X = xp(P)
        kiL_safe = X.where(kiL > 0, kiL, X.ones_like(kiL))
        return X.where(kiL > 0, (P - kpL * e_L - kdL * de_L) / kiL_safe, X.zeros_like(P))

    def commands(self, x: torch.Tensor, target: torch.Tensor):
        p = self.p
        q, qd, P, z = split_state(p, x)
        qd_ref = reference_velocity(self._prev_target, target, self.dt)
        self._prev_target = target.clone()
        e = target - q
        de = qd_ref - qd
        e_th, e_L, de_th, de_L = e[..., 0::2], e[..., 1::2], de[..., 0::2], de[..., 1::2]
        kp, ki, kd = (self._g(k, x) for k in ("kp_th", "ki_th", "kd_th"))
        kpL, kiL, kdL = (self._g(k, x) for k in ("kp_L", "ki_L", "kd_L"))
        kp, ki, kd, kpL, kiL, kdL = (torch.broadcast_to(g, e_th.shape)
                                     for g in (kp, ki, kd, kpL, kiL, kdL))
        if self.I_th is None or self.I_th.shape != e_th.shape:
            self.I_th = torch.zeros_like(e_th)
            self.I_L = self._bumpless(P, e_L, de_L, kpL, kiL, kdL)
        d = self.estimator.update(q, target)
        off_tau = -d[..., 0::2]
        off_P = -d[..., 1::2] / p.area
        if self.hysteresis_comp:
            off_P = off_P + hysteresis_pressure(p, z, q[..., 1::2])
        pd_tau = kp * e_th + kd * de_th + off_tau
        pd_P = kpL * e_L + kdL * de_L + off_P
        tm = torch.full_like(e_th, p.tau_max)
        self.I_th = self._integrate(self.I_th, e_th, ki, pd_tau, -tm, tm, self.dt)
        self.I_L = self._integrate(self.I_L, e_L, kiL, pd_P, torch.zeros_like(e_L),
                                   torch.full_like(e_L, p.P_max), self.dt)
        return pd_tau + ki * self.I_th, pd_P + kiL * self.I_L

    def floats_ready(self) -> bool:
        """One gain set (floats, per-DOF tuples or tensors broadcastable to [1, N])."""
        if self._seg_gains is None:
            one = torch.zeros(1, self.p.n, dtype=torch.float64)
            names = ("kp_th", "ki_th", "kd_th", "kp_L", "ki_L", "kd_L")
            try:
                g = [torch.broadcast_to(self._g(k, one), (1, self.p.n))[0].tolist() for k in names]
            except RuntimeError:  # several gain sets ([C, N], C > 1): one per rollout
                g = None
            self._seg_gains = list(zip(*g)) if g is not None else False
        return self._seg_gains is not False

    def commands_floats(self, x: list, target: list):
        """``commands`` for one rollout on Python floats (x: 6N, target: 2N; the batch-1 path of
        ``PressureCommanding``): the same law, segment by segment.  Returns (tau, P_cmd) lists."""
        p, dt = self.p, self.dt
        q, qd, P, z = split_state(p, x)
        qd_ref = reference_velocity(floats(self, "_prev_target"), target, dt)
        self._prev_target = target
        I_th, I_L = floats(self, "I_th"), floats(self, "I_L")
        start = I_th is None or I_L is None or len(I_th) != p.n
        d = self.estimator.update(q, target)
        tau, P_cmd, I_th_new, I_L_new = [], [], [], []
        for i, (kp, ki, kd, kpL, kiL, kdL) in enumerate(self._seg_gains):
            th, L = 2 * i, 2 * i + 1
            e_th, e_L = target[th] - q[th], target[L] - q[L]
            de_th, de_L = qd_ref[th] - qd[th], qd_ref[L] - qd[L]
            Ith, IL = (0.0, self._bumpless(P[i], e_L, de_L, kpL, kiL, kdL)) if start else \
                (I_th[i], I_L[i])
            off_tau = -d[th]
            off_P = -d[L] / p.area
            if self.hysteresis_comp:
                off_P = off_P + hysteresis_pressure(p, z[i], q[L])
            pd_tau = kp * e_th + kd * de_th + off_tau
            pd_P = kpL * e_L + kdL * de_L + off_P
            Ith = self._integrate(Ith, e_th, ki, pd_tau, -p.tau_max, p.tau_max, dt)
            IL = self._integrate(IL, e_L, kiL, pd_P, 0.0, p.P_max, dt)
            tau.append(pd_tau + ki * Ith)
            P_cmd.append(pd_P + kiL * IL)
            I_th_new.append(Ith)
            I_L_new.append(IL)
        self.I_th, self.I_L = I_th_new, I_L_new
        return tau, P_cmd


def gain_grid(**axes) -> list:
    """Cartesian product of gain values: gain_grid(kp_th=[..], kd_th=[..]) -> list of dicts."""
    names = list(axes)
    return [dict(zip(names, vals)) for vals in itertools.product(*(axes[k] for k in names))]


def _per_dof(v, n: int) -> list:
    v = [float(v)] * n if not isinstance(v, (list, tuple)) else [float(a) for a in v]
    return [v[i % len(v)] for i in range(n)]


def batched_gains(p: ArmParams, candidates: list) -> dict:
    """Stack candidate gain dicts (floats or per-DOF tuples) into tensors [C, N]."""
    return {k: torch.tensor([_per_dof(c[k], p.n) for c in candidates], dtype=torch.float64)
            for k in candidates[0]}


def tune_pid(p: ArmParams, rollout, stages: list, base: dict | None = None):
    """Per-DOF grid search for the PID gains, each stage one batched rollout.

    rollout(controller, batch) -> (rms_theta [B, N], rms_L [B, N]) runs the benchmark.
    stages: list of (kind, axes) with kind "joint" (axes over kp_th/ki_th/kd_th, scored by each
    joint's RMS error) or "bellows" (kp_L/ki_L/kd_L, scored by each bellows' RMS error).  In a
    stage every candidate applies one grid point to all DOFs of that kind (the other gains at
    the best values so far), and each DOF then keeps the grid point that minimized its own RMS
    error -- one loop per DOF, tuned on its own error, all candidates in one batched rollout.
    A final rollout confirms the assembled gains.  Returns (gains dict of per-DOF tuples,
    records: per stage the chosen grid point per DOF and its score, plus the confirmation).
    """
    best = {k: tuple(_per_dof(v, p.n)) for k, v in (TUNE_BASE if base is None else base).items()}
    records = []
    for kind, axes in stages:
        if kind not in ("joint", "bellows"):
            raise ValueError(f"stage kind {kind!r}; allowed: 'joint', 'bellows'")
        grid = gain_grid(**axes)
        cands = [dict(best, **g) for g in grid]
        ctrl = DecoupledPID(p, gains=batched_gains(p, cands))
        rms_th, rms_L = rollout(ctrl, len(cands))
        err = torch.nan_to_num(rms_th if kind == "joint" else rms_L, nan=float("inf"))
        pick = torch.argmin(err, 0)  # [N]
        for k in axes:
            best[k] = tuple(float(grid[int(pick[i])][k]) for i in range(p.n))
        records.append({"kind": kind, "axes": axes, "n_candidates": len(grid),
                        "chosen": {k: best[k] for k in axes},
                        "rms": [float(err[int(pick[i]), i]) for i in range(p.n)]})
    rms_th, rms_L = rollout(DecoupledPID(p, gains=batched_gains(p, [best])), 1)
    records.append({"kind": "confirm", "rms_theta": rms_th[0].tolist(), "rms_L": rms_L[0].tolist()})
    return best, records
