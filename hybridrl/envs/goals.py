"""Goal samplers for the goal-reaching task (paper, "Goal-conditioned MDP").

A sampler draws Cartesian goals p_goal together with a joint-space configuration q_goal that
reaches them.  Every sampler has the same interface, so that the environment can take any of
them (the paper's narrow and widened N = 3 tasks of section "The Teacher's Ceiling" are added
beside ``UniformGoalSampler`` by later issues)::

    p_goal, q_goal = sampler.sample(n, generator)     # p_goal: [n, 3] (m), q_goal: [n, 2N]

``generator`` is the caller's ``torch.Generator`` (the env's own one), so that a seeded env draws
the same goals on every run.  Samplers never touch the global RNG.

Two wrappers narrow any sampler for training: ``AdmittedGoalSampler`` keeps the goals the
teacher's canonicalization admits (q_goal := Canon(p_goal)), ``RegionGoalSampler`` the goals of a
hard region given by thresholds on ``goal_features`` (reach, bend, base yaw).
"""

from __future__ import annotations

import math

import numpy as np

import torch

from ..plant.kinematics import collision_report, forward_kinematics, joint_limits
from ..plant.params import ArmParams


class UniformGoalSampler:
    """Forward kinematics of uniform collision-free configurations with lengths above rest.

    theta_i ~ U(joint_limits(p, margin)) (yaw joints in [-pi, pi], pitch joints within their
    touching angle minus the 0.15 rad collision margin), L_i ~ U[L_rest, L_max]; draws that
    ``collision_report`` flags (adjacent or non-adjacent bellows) are rejected and redrawn, in
    batches, until ``n`` goals are accepted.

    Args:
        p: the arm's parameters (the *nominal* model the task is defined on).
        margin: joint-limit margin (rad) from the touching angle (paper: 0.15 rad).
        max_rounds: rejection rounds before giving up (a RuntimeError names the acceptance rate).
    """

    def __init__(self, p: ArmParams, margin: float = 0.15, max_rounds: int = 100):
        if not (math.isfinite(margin) and margin >= 0):
            raise ValueError(f"margin={margin!r} must be finite and >= 0 (rad)")
        self.p = p
        self.margin = float(margin)
        self.max_rounds = int(max_rounds)
        lo, hi = joint_limits(p, margin=self.margin)
        for i, (a, b) in enumerate(zip(lo, hi)):
            if not a < b:
                raise ValueError(f"joint {i + 1}: margin {margin} rad leaves an empty range "
                                 f"[{a:.4f}, {b:.4f}] rad")
        self.q_lo = [v for a in zip(lo, [p.L_rest] * p.n) for v in a]
        self.q_hi = [v for a in zip(hi, [p.L_max] * p.n) for v in a]

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32, device=None):
        """Draw ``n`` goals.  -> (p_goal [n, 3] in m, q_goal [n, 2N] in q order).

        Draws and the collision check run in float64 whatever ``dtype`` is, so that envs of
        either precision with the same seed get the same goals (to rounding).
        """
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n={n!r} must be a non-negative integer")
        if device is None:
            device = generator.device if generator is not None else torch.device("cpu")
        f64 = torch.float64
        lo = torch.tensor(self.q_lo, dtype=f64, device=device)
        hi = torch.tensor(self.q_hi, dtype=f64, device=device)
        accepted, count, drawn = [], 0, 0
        for _ in range(self.max_rounds):
            if count >= n:
                break
            m = max(2 * (n - count), 8)
            u = torch.rand(m, self.p.nq, generator=generator, dtype=f64, device=device)
            q = lo + (hi - lo) * u
            adj, non = collision_report(self.p, q)
            q = q[~(adj | non)]
            drawn += m
            accepted.append(q)
            count += q.shape[0]
        if count < n:
            raise RuntimeError(f"goal rejection sampling accepted {count} of {drawn} draws, "
                               f"fewer than the n={n} requested after {self.max_rounds} rounds")
        q = torch.cat(accepted, 0)[:n] if accepted else torch.zeros(0, self.p.nq, dtype=f64,
                                                                     device=device)
        return forward_kinematics(self.p, q).to(dtype), q.to(dtype)


def rejection_sample(draw, n: int, batch, max_rounds: int, describe):
    """Accumulate accepted goals until ``n``: the one rejection loop of every goal sampler.

    draw(m) -> (p_goal [m, 3], q_goal [m, 2N], keep [m] bool) draws m candidates and says which
    are accepted; batch(remaining) -> m sets the draw size.  Returns (p_goal [n, 3],
    q_goal [n, 2N], drawn) in float64.  After ``max_rounds`` draws without reaching n a
    RuntimeError says ``describe(count, drawn)``.
    """
    ps, qs, count, drawn = [], [], 0, 0
    for _ in range(max_rounds):
        if count >= n:
            break
        m = batch(n - count)
        p, q, keep = draw(m)
        drawn += m
        ps.append(p[keep])
        qs.append(q[keep])
        count += int(keep.sum())
    if count < n:
        raise RuntimeError(f"{describe(count, drawn)}, fewer than the n={n} requested after "
                           f"{max_rounds} rounds")
    return torch.cat(ps)[:n], torch.cat(qs)[:n], drawn


class CanonicalGoalSampler:
    """Goals of the N = 3 tasks of "The Teacher's Ceiling at Three Segments".

    Draws raw goals with ``UniformGoalSampler`` and admits each by its canonical posture
    (``hybridrl.teachers.ik``), returning that posture as ``q_goal`` (so ``q_goal`` equals
    ``Canon(p_goal)``, the teacher's target):

    * ``rule="first"`` (the *narrow* task): the N = 2 canonicalization (first converged IK
      candidate); admitted only if that posture holds within ``hold_frac`` (80 %) of the
      actuator limits;
    * ``rule="pressure_aware"`` (the *widened* task): the pressure-aware canonicalization;
      admitted if its chosen (best) posture holds within 80 % of the limits.

    ``stats`` accumulates the admission counts over all draws: drawn, ik_rejected (no start
    converged), not_holdable, admitted.
    """

    RULES = ("first", "pressure_aware")

    def __init__(self, p: ArmParams, rule: str = "first", margin: float = 0.15,
                 hold_frac: float = 0.8, ik_config=None, max_rounds: int = 50):
        if rule not in self.RULES:
            raise ValueError(f"rule={rule!r}; allowed: {self.RULES}")
        from ..teachers.ik import IKConfig

        self.p = p
        self.rule = rule
        self.hold_frac = float(hold_frac)
        self.cfg = ik_config or IKConfig(hold_frac=hold_frac)
        self.raw = UniformGoalSampler(p, margin=margin)
        self.max_rounds = int(max_rounds)
        self.stats = {"drawn": 0, "ik_rejected": 0, "not_holdable": 0, "admitted": 0}

    def canonicalize(self, p_goal: torch.Tensor):
        """Canonical postures of goals: (q [G, 2N] float64, ok [G], holdable [G])."""
        from ..teachers.ik import (canonicalize_first, canonicalize_pressure_aware,
                                   holding_feasible)

        fn = canonicalize_first if self.rule == "first" else canonicalize_pressure_aware
        c = fn(self.p, p_goal.to(torch.float64), self.cfg)
        hold = c.ok & holding_feasible(self.p, c.q, self.hold_frac)
        return c.q, c.ok, hold

    def sample(self, n: int, generator: torch.Generator | None = None,
               dtype: torch.dtype = torch.float32, device=None):
        """Draw ``n`` admitted goals.  -> (p_goal [n, 3] m, q_goal [n, 2N] canonical postures)."""
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"n={n!r} must be a non-negative integer")
        def draw(m):
            g, _ = self.raw.sample(m, generator, dtype=torch.float64, device=device)
            q, ok, hold = self.canonicalize(g)
            self.stats["drawn"] += m
            self.stats["ik_rejected"] += int((~ok).sum())
            self.stats["not_holdable"] += int((ok & ~hold).sum())
            self.stats["admitted"] += int(hold.sum())
            return g, q, hold

        p, q, _ = rejection_sample(
            draw, n, lambda r: max(int(1.5 * r) + 4, 8), self.max_rounds,
            lambda c, d: f"{self.rule} canonicalization admitted {c} of {d} goals ({self.stats})")
        return p.to(dtype), q.to(dtype)


class NarrowGoalSampler(CanonicalGoalSampler):
    """The narrow task: N = 2 canonicalization, admitted if holdable within 80 % of limits."""

    def __init__(self, p: ArmParams, **kw):
        super().__init__(p, rule="first", **kw)


class WidenedGoalSampler(CanonicalGoalSampler):
    """The widened task: pressure-aware canonicalization, admitted by best posture."""

    def __init__(self, p: ArmParams, **kw):
        super().__init__(p, rule="pressure_aware", **kw)


def admission_rates(p: ArmParams, n: int = 400, seed: int = 0) -> dict:
    """Admission statistics of the narrow and widened rules on the same ``n`` raw draws."""
    g = torch.Generator().manual_seed(seed)
    p_goal, _ = UniformGoalSampler(p).sample(n, g, dtype=torch.float64)
    out = {}
    for name, cls in (("narrow", NarrowGoalSampler), ("widened", WidenedGoalSampler)):
        s = cls(p)
        q, ok, hold = s.canonicalize(p_goal)
        out[name] = {"drawn": n, "ik_rejected": int((~ok).sum()),
                     "not_holdable": int((ok & ~hold).sum()), "admitted": int(hold.sum()),
                     "admission_rate": float(hold.double().mean())}
    return out


# "raw" is the paper's name for the uniform distribution (tasks raw | narrow | widened)
GOAL_SAMPLERS = {"uniform": UniformGoalSampler, "raw": UniformGoalSampler,
                 "narrow": NarrowGoalSampler, "widened": WidenedGoalSampler}


# ---------------------------------------------------------------------------------------------
# goal features and the samplers that wrap a task's sampler (teacher-admitted goals, hard regions)
# ---------------------------------------------------------------------------------------------
def goal_features(p, p_goal, q_goal) -> dict:
    """Diagnostic coordinates of goals and their canonical postures (the one definition, also
    used by hard-region DAgger, ``RegionGoalSampler``, and the failure diagnostic).

    reach: |p_goal| (m, from the base origin); bend: norm of the pitch-joint angles of q_goal
    (rad); base_yaw: |theta_1| of q_goal (rad).  p_goal: [G, 3], q_goal: [G, 2N], torch or
    numpy -> {name: [G]} of the same kind.
    """
    as_np = isinstance(p_goal, np.ndarray)
    pg = torch.as_tensor(p_goal, dtype=torch.float64)
    th = torch.as_tensor(q_goal, dtype=torch.float64)[..., 0::2]
    pitch = [i for i in range(p.n) if p.is_pitch(i)]
    bend = th[..., pitch].norm(dim=-1) if pitch else torch.zeros_like(th[..., 0])
    out = {"reach": pg.norm(dim=-1), "bend": bend, "base_yaw": th[..., 0].abs()}
    return {k: v.numpy() for k, v in out.items()} if as_np else out


class AdmittedGoalSampler:
    """Goals of ``base`` that the teacher's canonicalization admits, with q_goal := Canon(p_goal).

    ``canonicalize(p_goal [G, 3]) -> (q_goal [G, 2N], ok [G])``.  Rejection-samples the base
    sampler in batches; ``n_drawn``/``n_rejected`` count draws.  Used for every *training*
    rollout, so that the env's ``goal_q`` is the canonical posture the teacher tracks (the
    labels of Algorithm 1, line 2).
    """

    def __init__(self, base, canonicalize, max_rounds: int = 50):
        self.base, self.canonicalize, self.max_rounds = base, canonicalize, int(max_rounds)
        self.n_drawn = self.n_rejected = 0

    def sample(self, n: int, generator=None, dtype=torch.float32, device=None):
        def draw(m):
            p, _ = self.base.sample(m, generator, dtype=torch.float64, device=device)
            q, ok = self.canonicalize(p.double().cpu().numpy())
            ok = torch.as_tensor(np.asarray(ok), dtype=torch.bool)
            self.n_drawn += m
            self.n_rejected += int((~ok).sum())
            return p, torch.as_tensor(np.asarray(q), dtype=torch.float64), ok

        p, q, _ = rejection_sample(draw, n, lambda r: max(r, 4) + r // 8, self.max_rounds,
                                   lambda k, d: f"the teacher admitted {k} of {d} goals drawn")
        return p.to(dtype), q.to(dtype)


class RegionGoalSampler:
    """Hard-region goals: rejection-samples ``base`` for goals inside a region given by
    thresholds on ``goal_features`` (paper: "reach below 0.317 m or bend above 0.6 rad").

    region: dict with any of ``reach_max``, ``reach_min`` (m), ``bend_min``, ``bend_max``,
    ``yaw_min``, ``yaw_max`` (rad) and ``combine`` ("any": a goal inside any threshold counts,
    "all": inside every one).  Wrap the ``AdmittedGoalSampler`` so that bend is measured on the
    canonical posture.
    """

    KEYS = {"reach_max": ("reach", "lt"), "reach_min": ("reach", "gt"),
            "bend_min": ("bend", "gt"), "bend_max": ("bend", "lt"),
            "yaw_min": ("base_yaw", "gt"), "yaw_max": ("base_yaw", "lt")}

    def __init__(self, base, params: ArmParams, region: dict, max_rounds: int = 200):
        region = {k: v for k, v in dict(region).items() if v is not None}
        combine = region.pop("combine", "any")
        unknown = set(region) - set(self.KEYS)
        if unknown:
            raise ValueError(f"algo.hard_region has unknown keys {sorted(unknown)}; allowed: "
                             f"{sorted(self.KEYS) + ['combine']}")
        if not region:
            raise ValueError("algo.hard_region needs at least one threshold "
                             f"({sorted(self.KEYS)})")
        if combine not in ("any", "all"):
            raise ValueError(f"algo.hard_region.combine={combine!r}; allowed: 'any', 'all'")
        self.base, self.params, self.region, self.combine = base, params, region, combine
        self.max_rounds = int(max_rounds)

    def inside(self, p_goal, q_goal) -> torch.Tensor:
        f = goal_features(self.params, p_goal.double(), q_goal.double())
        tests = []
        for k, v in self.region.items():
            name, op = self.KEYS[k]
            tests.append(f[name] < v if op == "lt" else f[name] > v)
        t = torch.stack(tests)
        return t.any(0) if self.combine == "any" else t.all(0)

    def sample(self, n: int, generator=None, dtype=torch.float32, device=None):
        def draw(m):
            p, q = self.base.sample(m, generator, dtype=torch.float64, device=device)
            return p, q, self.inside(p, q)

        p, q, _ = rejection_sample(draw, n, lambda r: max(2 * r, 8), self.max_rounds,
                                   lambda k, d: f"hard region {self.region} accepted {k} of {d} goals")
        return p.to(dtype), q.to(dtype)
