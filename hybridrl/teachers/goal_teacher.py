"""The MPC teacher for goal reaching (paper, Algorithm 1 and "Canonicalization makes labels a
function"):  pi*(o) = u_MPC(x, q_goal = Canon(p_goal)).

* ``make_teacher_policy(params, teacher_cfg, task)``: a protocol policy (``reset(td)``,
  ``act(td)``) for the goal env that canonicalizes every episode's goal on reset and runs the
  controller on the plant state, returning the student's normalized action (exact inverse of
  the env's action map).  Optional integral action (the disturbance estimator) with a gate:
  the estimator integrates only while the end effector is within ``gate_radius`` of the goal.
* ``FreshLabels``: the teacher's fresh solve at every state an evaluated policy visits (the
  diagnostic's action gap).
* The labels of single states for the labeller pool (``TeacherFactory``, ``GoalLabeller``,
  ``estimator_trace``) are ``goal_labeller``'s (importable from here too).

``teacher_cfg``: a typed teacher config (``hybridrl.config.TeacherConfig`` /
``MPCTeacherConfig``) or a mapping of overrides on ``conf/teacher/<name>.yaml``
(``hybridrl.config.teacher_config``: the YAML holds every default and documents each key;
the schema checks them).  ``canon`` null is chosen by task: pressure_aware on the widened task,
first otherwise.
"""

from __future__ import annotations

import torch

from ..config import teacher_config
from ..plant.params import ArmParams
from .estimator import DisturbanceEstimator
from .observer import DisturbanceObserver
from .ik import (IKConfig, canonicalize_first, canonicalize_pressure_aware, home,
                 yaw_start_configs)

IK_STARTS = ("home", "yaw")


def default_canon(task: str) -> str:
    return "pressure_aware" if task == "widened" else "first"


def ik_config(cfg) -> IKConfig:
    """The teacher's IK settings: ``IKConfig`` with the typed teacher config's
    ``ik_accept_tol``."""
    return IKConfig(accept_tol=float(teacher_config(cfg).ik_accept_tol))


def make_controller(p: ArmParams, cfg=None, estimator=None):
    """The teacher's controller on the nominal model ``p`` (a ``Controller``).  cfg: a typed
    teacher config or a mapping of overrides on ``conf/teacher/<name>.yaml``
    (``hybridrl.config.teacher_config``)."""
    cfg = teacher_config(cfg)
    if cfg.name == "mpc":
        from .mpc import TwoTimescaleMPC

        observer = (DisturbanceObserver(p, T_o=float(cfg.observer_T),
                                        T_o_bellows=float(cfg.observer_T_bellows),
                                        channels=cfg.observer_channels)
                    if cfg.observer else None)
        return TwoTimescaleMPC(p, estimator=estimator, hysteresis_comp=cfg.hysteresis_comp,
                               horizon=int(cfg.horizon), observer=observer,
                               inertia_scaling=cfg.inertia_scaling)
    from .lqr import LQR

    return LQR(p, estimator=estimator, hysteresis_comp=cfg.hysteresis_comp)


def canonicalize(p: ArmParams, p_goal: torch.Tensor, rule: str, cfg: IKConfig = IKConfig(),
                 starts: str | None = None):
    """Canon(p_goal): (q_goal [G, 2N] float64, ok [G] bool) under ``rule``.

    starts: the first rule's IK starts, "home", "yaw" (the ordered base-yaw starts) or None
    (home at N <= 2, yaw at N >= 3: the paper).  cfg: the IK settings (the teacher's:
    ``ik_config``, with its best-residual admission ``accept_tol``; the first rule only).  The pressure-aware rule always uses the yaw
    starts.  At N = 2 the yaw starts admit 98 % of raw goals against 89 % from home alone.
    """
    if rule == "pressure_aware":
        c = canonicalize_pressure_aware(p, p_goal.to(torch.float64), cfg)
    else:
        st = None
        if starts == "home":
            st = home(p).unsqueeze(0)
        elif starts == "yaw":
            st = yaw_start_configs(p, cfg)
        c = canonicalize_first(p, p_goal.to(torch.float64), cfg, starts=st)
    return c.q, c.ok


class GatedEstimator:
    """The shared disturbance estimator, integrating only for envs inside the gate.

    ``mask`` [B] bool is set by the caller before each ``update``; outside the gate the error
    fed to the estimator is zero, so d_hat is held (paper: gating "to within 3 cm of the goal").
    """

    def __init__(self, inner: DisturbanceEstimator):
        self.inner = inner
        self.mask = None

    def reset(self, batch: int) -> None:
        self.inner.reset(batch)
        self.mask = None

    @property
    def value(self):
        return self.inner.value

    def update(self, q: torch.Tensor, q_d: torch.Tensor) -> torch.Tensor:
        if self.mask is not None:
            q_d = torch.where(self.mask.unsqueeze(-1), q_d, q)
        return self.inner.update(q, q_d)


class TeacherPolicy:
    """Protocol policy of the goal-reaching teacher (see the module docstring)."""

    action_mode = "normalized"

    def __init__(self, params: ArmParams, teacher_cfg=None, task: str = "raw"):
        self.p = params
        self.cfg = teacher_config(teacher_cfg)
        self.rule = self.cfg.canon or default_canon(task)
        est = None
        if self.cfg.estimator:
            est = GatedEstimator(DisturbanceEstimator(params))
        self.estimator = est
        self.gate_radius = float(self.cfg.gate_radius)
        self.controller = make_controller(params, self.cfg, estimator=est)
        self.q_goal = None
        self.goal_ok = None

    def reset(self, td) -> None:
        goal = td.get("desired_goal")
        q, ok = canonicalize(self.p, goal, self.rule, ik_config(self.cfg),
                             starts=self.cfg.ik_starts)
        # rejected goals (no IK candidate converged, none within ik_accept_tol) are regulated
        # to home: they count as teacher failures in the protocol, never silently dropped
        q = torch.where(ok.unsqueeze(-1), q, home(self.p).expand_as(q))
        self.q_goal, self.goal_ok = q, ok
        self.controller.reset(goal.shape[0])

    @torch.no_grad()
    def act(self, td) -> torch.Tensor:
        x = td.get("state")
        if self.estimator is not None:
            d = (td.get("achieved_goal") - td.get("desired_goal")).norm(dim=-1)
            self.estimator.mask = d < self.gate_radius
        a = self.controller.act_normalized(x.double(), self.q_goal)
        return a.to(x.dtype)


def make_teacher_policy(params: ArmParams, teacher_cfg=None,
                        task: str = "raw") -> TeacherPolicy:
    """The teacher as a protocol policy for ``hybridrl.eval.protocol.evaluate``."""
    return TeacherPolicy(params, teacher_cfg, task)


class FreshLabels:
    """``label_fn`` for ``hybridrl.eval.protocol.evaluate``: the teacher's fresh solve at every
    state the evaluated policy visits (the labels DAgger would give there), batched in-process,
    for the diagnostic's *action gap*.  td -> action [B, 2N] (normalized)."""

    def __init__(self, params: ArmParams, teacher_cfg=None, task: str = "raw"):
        self.p = params
        self.cfg = teacher_config(teacher_cfg)
        self.rule = self.cfg.canon or default_canon(task)
        self.controller = make_controller(params, self.cfg)
        self._goal = None
        self.q_goal = None

    @torch.no_grad()
    def __call__(self, td) -> torch.Tensor:
        goal, x = td.get("desired_goal"), td.get("state")
        if self._goal is None or self._goal.shape != goal.shape or not torch.equal(self._goal, goal):
            q, ok = canonicalize(self.p, goal, self.rule, ik_config(self.cfg),
                                 starts=self.cfg.ik_starts)
            self.q_goal = torch.where(ok.unsqueeze(-1), q, home(self.p).expand_as(q))
            self._goal = goal.clone()
        self.controller.reset(goal.shape[0])  # held commands cleared: a fresh outer solve
        return self.controller.act_normalized(x.double(), self.q_goal).to(x.dtype)


# the labelling job lives in ``goal_labeller``; its names stay importable from here (the
# pipeline's ``teacher_api`` is this module: ``make_teacher_policy`` and ``TeacherFactory``),
# resolved on first use (goal_labeller imports this module)
_LABELLER = ("FixedDisturbance", "GoalLabeller", "TeacherFactory", "estimator_trace")


def __getattr__(name: str):
    if name in _LABELLER:
        from . import goal_labeller

        return getattr(goal_labeller, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["FreshLabels", "GatedEstimator", "IK_STARTS", "TeacherPolicy", "canonicalize",
           "default_canon", "ik_config", "make_controller", "make_teacher_policy", *_LABELLER]
