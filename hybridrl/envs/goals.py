"""Goal samplers for the goal-reaching task (paper, "Goal-conditioned MDP").

A sampler draws Cartesian goals p_goal together with a joint-space configuration q_goal that
reaches them.  Every sampler has the same interface, so that the environment can take any of
them (the paper's narrow and widened N = 3 tasks of section "The Teacher's Ceiling" are added
beside ``UniformGoalSampler`` by later issues)::

    p_goal, q_goal = sampler.sample(n, generator)     # p_goal: [n, 3] (m), q_goal: [n, 2N]

``generator`` is the caller's ``torch.Generator`` (the env's own one), so that a seeded env draws
the same goals on every run.  Samplers never touch the global RNG.
"""

from __future__ import annotations

import math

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
