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


GOAL_SAMPLERS = {"uniform": UniformGoalSampler}
