"""The teacher's labels (paper, Algorithm 1: the DAgger labels pi*(x, q_goal)): what the
goal-reaching teacher (``goal_teacher``) would command at a given state, one state at a time,
for the labeller pool.

* ``TeacherFactory(params_dict, teacher_cfg)``: picklable, for the pool's workers;
  ``factory()`` returns a ``GoalLabeller`` with ``label(x, q_goal, d_hat=None) -> (action,
  ok)`` (a fresh outer solve at each state, ok False on a failed QP solve; with ``d_hat`` the
  estimator teacher's, its disturbance estimate at that state given),
  ``label_with_jacobian(x, q_goal, d_hat=None) -> (action, jac, ok)`` (MPC teacher: also
  d action / d x_slow [M, 2N, 4N] by the QP's sensitivity, ``teachers.sensitivity``) and
  ``canonicalize(p_goal) -> (q_goal, ok)``.
* ``estimator_trace(...)``: the estimate d_hat the gated estimator teacher would hold at every
  state of recorded trajectories (a function of the trajectory alone), so that a stateful
  teacher still labels states one at a time; ``FixedDisturbance`` hands it to the controller.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import torch

from ..config import teacher_config
from ..plant.params import ArmParams
from .estimator import DisturbanceEstimator
from .goal_teacher import canonicalize, ik_config, make_controller
from .sensitivity import affine_term_jacobian, command_jacobian, feedforward_jacobian


class FixedDisturbance:
    """An estimator stand-in that returns a given d_hat [M, 2N] (labels of the estimator teacher
    at states whose estimate is known: ``estimator_trace``)."""

    def __init__(self, d_hat: torch.Tensor):
        self.d = d_hat

    def reset(self, batch: int) -> None:
        if batch != self.d.shape[0]:
            raise ValueError(f"FixedDisturbance holds {self.d.shape[0]} rows, reset for {batch}")

    @property
    def value(self):
        return self.d

    def update(self, q: torch.Tensor, q_d: torch.Tensor) -> torch.Tensor:
        return self.d.to(dtype=q.dtype, device=q.device)


def estimator_trace(p: ArmParams, q: torch.Tensor, q_goal: torch.Tensor, near: torch.Tensor,
                    start: torch.Tensor, estimator: DisturbanceEstimator | None = None
                    ) -> torch.Tensor:
    """d_hat [M, 2N] of the gated disturbance estimator along recorded trajectories.

    q [M, 2N] (rad, m) and q_goal [M, 2N]: the joint state and the canonical goal at each
    recorded step; near [M] bool: the end effector inside the gate (|p_ee - p_goal| <
    gate_radius) at that step; start [M] bool: the step begins an episode.  Rows are episodes
    laid end to end, each in time order with every step present (a strided subset is not a
    trajectory).  estimator: whose gains K_I and step dt (default ``DisturbanceEstimator(p)``,
    the teacher's).  As ``TeacherPolicy.act`` -> ``DisturbanceEstimator.update`` (paper,
    "Disturbance estimator"), the estimate used at step t already integrates step t:

        d_hat_t = dt K_I sum_{k <= t, near_k} (q_k - q_goal)   (sums restart at every episode)
    """
    if not (q.shape == q_goal.shape and q.shape[-1] == p.nq and q.dim() == 2):
        raise ValueError(f"q {tuple(q.shape)} and q_goal {tuple(q_goal.shape)} must be [M, {p.nq}]")
    M = q.shape[0]
    if near.shape != (M,) or start.shape != (M,):
        raise ValueError(f"near {tuple(near.shape)} and start {tuple(start.shape)} must be [{M}]")
    if M and not bool(start[0]):
        raise ValueError("the first row must start an episode (start[0] is False)")
    est = estimator or DisturbanceEstimator(p)
    e = est.dt * est._K * (q.double() - q_goal.double()) * near.double().unsqueeze(-1)
    cs = torch.cumsum(e, 0)
    # the running sum at the row before each episode's start, carried over the episode
    first = torch.cummax(torch.where(start, torch.arange(M), torch.zeros(M, dtype=torch.long)),
                         0).values
    before = torch.where((first > 0).unsqueeze(-1), cs[(first - 1).clamp_min(0)],
                         torch.zeros_like(cs))
    return cs - before


class GoalLabeller:
    """Stateless labels of the teacher: the action it would command at each state."""

    def __init__(self, params: ArmParams, teacher_cfg=None):
        self.p = params
        self.cfg = teacher_config(teacher_cfg)
        self.controller = make_controller(params, self.cfg)
        # QPs by goal, least recently used first: the fresh-solve demonstrator labels one state of
        # each of its B envs per step, so every env's goal must stay set up between steps
        self._qp_cache = OrderedDict()
        self.qp_cache_size = 512

    def canonicalize(self, p_goal, rule: str | None = None):
        q, ok = canonicalize(self.p, torch.as_tensor(p_goal), rule or self.cfg.canon
                             or "first", ik_config(self.cfg), starts=self.cfg.ik_starts)
        return q.numpy(), ok.numpy()

    @torch.no_grad()
    def label(self, x, q_goal, d_hat=None):
        """x: [M, 6N], q_goal: [M, 2N] (numpy), d_hat: [M, 2N] or None -> (action [M, 2N]
        normalized, ok [M] bool).

        Each state gets a fresh outer solve (held commands and integrators cleared); the QP of a
        goal is built once and reused while consecutive rows share that goal.  With ``d_hat``
        the solve subtracts that disturbance estimate from its feedforward (the estimator
        teacher at a state whose estimate ``estimator_trace`` computed).
        """
        a, _, ok, _ = self._label(x, q_goal, d_hat, jacobian=False)
        return a, ok

    @torch.no_grad()
    def label_with_jacobian(self, x, q_goal, d_hat=None, info: bool = False):
        """``label`` with the label's Jacobian with respect to the slow state (MPC teacher).

        x: [M, 6N], q_goal: [M, 2N], d_hat: [M, 2N] or None, as ``label``.  -> (action [M, 2N]
        normalized (``label``'s, to the solver's round-off), jac [M, 2N, 4N], ok [M] bool), where

            jac[m, j, 4 i + c] = d action_j / d x_slow_{4 i + c},   c = 0..3: theta_i (rad),
                                 theta'_i (rad/s), L_i (m), L'_i (m/s)

        i.e. x_slow = x.unflatten(-1, (N, 6))[..., :4].flatten(-2): the label depends on x
        through x_slow alone (with ``hysteresis_comp`` also on the Bouc-Wen states z, held
        fixed here).  jac is the derivative of the QP's exact minimizer with its active set
        fixed (``StageQP.sensitivity``: one sparse factorization per label, shared by the rows
        of a goal that have the same active set, more where the active set read from the
        multipliers needs corrections), chained through the feedforward, the affine
        correction, the clip at the actuator limits (zero rows where a command saturates) and
        the action map (constant scaling 1 / tau_max and 2 / P_max); ``teachers.sensitivity``
        documents the chain.  Where the active set changes the label is not differentiable and
        jac is one side's derivative.  ok False (and jac NaN) on a failed solve and where the
        sensitivity is not ok (singular reduced KKT matrix, no consistent active set).  With
        ``info`` a fourth value is returned: the list [M] of each row's ``qp.QPSensitivity``
        (None where the solve failed).
        """
        a, jac, ok, sens = self._label(x, q_goal, d_hat, jacobian=True)
        return (a, jac, ok, sens) if info else (a, jac, ok)

    def _label(self, x, q_goal, d_hat, jacobian: bool):
        xt = torch.as_tensor(np.asarray(x), dtype=torch.float64)
        qt = torch.as_tensor(np.asarray(q_goal), dtype=torch.float64)
        M = xt.shape[0]
        n = self.p.n
        dt_ = None
        if d_hat is not None:
            dt_ = torch.as_tensor(np.asarray(d_hat), dtype=torch.float64)
            if dt_.shape != (M, self.p.nq):
                raise ValueError(f"d_hat has shape {tuple(dt_.shape)}, expected {(M, self.p.nq)}")
        out = np.zeros((M, self.p.nq))
        ok = np.ones(M, dtype=bool)
        jac = np.full((M, self.p.nq, 4 * n), np.nan) if jacobian else None
        sens = [None] * M if jacobian else None
        c = self.controller
        name = self.cfg.name
        if name == "lqr":
            if jacobian:
                raise ValueError("label_with_jacobian needs the MPC teacher (teacher.name='mpc'), "
                                 "got 'lqr'")
            own = c.estimator  # the LQR always holds one (disabled without integral action)
            if dt_ is not None:
                c.estimator = FixedDisturbance(dt_)
            c.reset(M)
            a = c.act_normalized(xt, qt)
            c.estimator = own
            return a.numpy(), None, np.isfinite(a.numpy()).all(-1), None
        # d action / d (tau, P_cmd): the action map's constant scaling (hybridrl.actions)
        a_scale = np.tile([1.0 / self.p.tau_max, 2.0 / self.p.P_max], n)
        own_record = c.record
        # rows sharing a goal share one QP: the solver is set up once per goal (per worker) and
        # every state of the group is a fresh outer solve on it (held commands cleared)
        start = 0
        while start < M:
            stop = start + 1
            while stop < M and torch.equal(qt[stop], qt[start]):
                stop += 1
            q_ref = qt[start]
            key = tuple(q_ref.tolist())
            qp = self._qp_cache.get(key)
            Mg = stop - start
            c.reset(Mg)
            if qp is None:
                # the MPC builds (and linearizes) env 0's QP on its first solve; keep it
                c._qps = [None] * Mg
                c._q_lin = [None] * Mg
                c._linearize(0, self._clip_ref(q_ref).numpy())
                qp = (c._qps[0], c._q_lin[0])
                self._qp_cache[key] = qp
                while len(self._qp_cache) > self.qp_cache_size:
                    self._qp_cache.popitem(last=False)  # the least recently used goal
            else:
                self._qp_cache.move_to_end(key)
            c._qps = [qp[0]] * Mg
            c._q_lin = [qp[1]] * Mg
            for q_ in (qp[0], getattr(qp[0], "soft_twin", None)):
                if q_ is not None:  # the solutions' primal-dual points, for the sensitivity
                    q_.keep_kkt = jacobian
            own = c.estimator
            if dt_ is not None:
                c.estimator = FixedDisturbance(dt_[start:stop])
            if jacobian:
                c.record = []  # the outer solve of every row: its QP, data and solution
            try:
                a = c.act_normalized(xt[start:stop], qt[start:stop])
            finally:
                c.estimator = own
                rec, c.record = c.record, own_record
            out[start:stop] = a.numpy()
            ok[start:stop] = (c.failures == 0) & np.isfinite(out[start:stop]).all(-1)
            if jacobian:
                tq = self._clip_ref(q_ref).expand(Mg, -1)  # the target the MPC used
                J_ff = feedforward_jacobian(c, tq, xt[start:stop])
                J_aff = [None] * Mg
                if c.affine_correction:  # k* and Bd_P: on the group's (hard) QP
                    dx0 = np.stack([r["dx0"] for r in rec])
                    xs = dx0 + np.stack([r["sol"].extra["x_star"] for r in rec])
                    J_aff = affine_term_jacobian(c, qp[0], xs, dx0)
                caches = {}  # per QP object (hard, soft twin): factorizations by active set
                for j, r in enumerate(rec):  # one outer solve per row, env order
                    m = start + r["env"]
                    if not ok[m]:
                        continue
                    J_u, sens[m] = command_jacobian(c, r, J_ff[r["env"]], J_aff[j],
                                                    caches.setdefault(id(r["qp"]), {}))
                    if sens[m].ok:
                        jac[m] = a_scale[:, None] * J_u
                    else:
                        ok[m] = False
            start = stop
        return out, jac, ok, sens

    def _clip_ref(self, q_ref: torch.Tensor) -> torch.Tensor:
        q = q_ref.clone()
        q[1::2] = q[1::2].clamp(self.p.L_min, self.p.L_max)  # as TwoTimescaleMPC.act does
        return q


class TeacherFactory:
    """Picklable factory of ``GoalLabeller`` for the labeller pool's workers."""

    def __init__(self, params_dict: dict, teacher_cfg=None):
        self.params_dict = dict(params_dict)
        self.teacher_cfg = teacher_config(teacher_cfg)

    def __call__(self) -> GoalLabeller:
        return GoalLabeller(ArmParams.from_dict(self.params_dict), self.teacher_cfg)
