"""The goal-reaching evaluation protocol (paper, "Problem Setting", "Metrics").

An episode starts at home, runs at most 500 steps, and succeeds if the end effector stays
inside 10 mm of the goal for 20 consecutive steps (*settled*).  ``evaluate`` rolls out any
policy on the batched env over a seeded goal draw and returns the settled-success, collision
(adjacent / non-adjacent) and divergence rates with Wilson 95 % intervals, the mean steps to
settle and the final-distance distribution.  Seeds 1000 and 2000 are the evaluation seeds,
disjoint from every training goal seed.

A *policy* for the protocol is an object with

    reset(td)  -> None                # td: the env's reset tensordict (goals, states) for a batch
    act(td)    -> action [B, 2N]       # in the env's action mode (``policy.action_mode``)

Students wrap their network (``PolicyAdapter``: observation -> action); teachers canonicalize
the goal on ``reset`` and act on the plant state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..envs.goal_env import HybridArmEnv
from ..plant.params import ArmParams
from ..rollout import episodes as run_episodes
from .metrics import rate

EVAL_SEEDS = (1000, 2000)

# outcome codes per episode
SETTLED, COLLISION, DIVERGED, TIMEOUT = 0, 1, 2, 3
OUTCOMES = {SETTLED: "settled", COLLISION: "collision", DIVERGED: "diverged", TIMEOUT: "timeout"}


class PolicyAdapter:
    """Wrap ``fn(observation [B, D]) -> action [B, 2N]`` (a student, an exported file) as a
    protocol policy acting on the env's ``observation`` key.  A stateful ``fn`` (one with
    ``stateful`` true and ``initial_carry(B)``: ``hybridrl.robust``'s exports) is called as
    ``fn(observation, carry) -> (action, carry_next)``, its carry zeroed at ``reset``."""

    def __init__(self, fn, action_mode: str = "normalized"):
        self.fn = fn
        self.action_mode = action_mode
        self.stateful = bool(getattr(fn, "stateful", False))
        self.carry = None

    def reset(self, td) -> None:
        if self.stateful:
            self.carry = self.fn.initial_carry(td.batch_size[0])

    @torch.no_grad()
    def act(self, td) -> torch.Tensor:
        if self.stateful:
            a, self.carry = self.fn(td.get("observation"), self.carry)
            return a
        return self.fn(td.get("observation"))


@dataclass
class EvalResult:
    """Protocol figures (rates as {"rate", "low", "high", "k", "n"}) and per-episode records."""

    success: dict
    collision: dict
    collision_adjacent: dict
    collision_non_adjacent: dict
    divergence: dict
    mean_steps_to_settle: float
    final_distance_mm: dict
    episodes: int
    seed: int
    records: dict = field(default_factory=dict)  # numpy arrays per episode

    def summary(self) -> dict:
        """JSON-serialisable summary (no per-episode arrays)."""
        return {k: getattr(self, k) for k in ("success", "collision", "collision_adjacent",
                                               "collision_non_adjacent", "divergence",
                                               "mean_steps_to_settle", "final_distance_mm",
                                               "episodes", "seed")}


def evaluate(policy, params: ArmParams, episodes: int = 500, seed: int = 1000,
             goal_sampler=None, max_steps: int = 500, batch: int | None = None,
             env_kwargs: dict | None = None, progress=None, record_actions: bool = False,
             label_fn=None) -> EvalResult:
    """Roll ``policy`` out from home on ``episodes`` seeded goals; see the module docstring.

    params: the *plant's* parameters (perturb them for robustness runs; give ``goal_sampler``
    built on the nominal model so that the goals stay the nominal task's).  batch: envs stepped
    at once (default: all episodes).  progress: optional callable(n_steps) for a progress bar.
    label_fn: optional ``(td) -> teacher action [B, 2N]`` evaluated along the policy's own
    trajectory (the diagnostic *action gap*: mean |a_policy - a_teacher| per episode).
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes!r} must be >= 1")
    batch = min(int(batch or episodes), episodes)
    kw = dict(env_kwargs or {})
    kw.setdefault("action_mode", getattr(policy, "action_mode", "normalized"))
    rec = {k: [] for k in ("outcome", "settle_step", "final_dist", "min_dist", "p_goal",
                           "goal_q", "x_final", "adjacent", "non_adjacent", "max_streak",
                           "action_gap")}
    gen = torch.Generator().manual_seed(int(seed))
    done_eps = 0
    while done_eps < episodes:
        B = min(batch, episodes - done_eps)
        env = HybridArmEnv(params, batch_size=B, max_steps=max_steps, goal_sampler=goal_sampler,
                           seed=int(torch.randint(0, 2**62, (1,), generator=gen)), **kw)
        alive = torch.ones(B, dtype=torch.bool)
        outcome = torch.full((B,), TIMEOUT, dtype=torch.long)
        settle_step = torch.full((B,), -1, dtype=torch.long)
        final = torch.zeros(B, dtype=torch.float64)
        min_d = torch.full((B,), float("inf"), dtype=torch.float64)
        streak = torch.zeros(B, dtype=torch.long)
        adj_any = torch.zeros(B, dtype=torch.bool)
        non_any = torch.zeros(B, dtype=torch.bool)
        gap_sum = torch.zeros(B, dtype=torch.float64)
        gap_n = torch.zeros(B, dtype=torch.float64)
        start = {}

        def reset(td):
            policy.reset(td)
            start["td"] = td

        def act(td):
            a = policy.act(td)
            if label_fn is not None:  # the teacher's action at the policy's own state
                a_star = label_fn(td)
                g = (a.double() - a_star.double()).norm(dim=-1)
                gap_sum.add_(torch.where(alive, g, torch.zeros_like(g)))
                gap_n.add_(alive.double())
            return a

        x_final = None
        for st in run_episodes(env, act, max_steps, reset=reset, progress=progress):
            if x_final is None:
                td0 = start["td"]
                rec["p_goal"].append(td0.get("desired_goal").double().numpy())
                rec["goal_q"].append(td0.get("goal_q").double().numpy())
                x_final = td0.get("state").double().clone()
            t, out = st.t, st.next
            d = out.get("dist").squeeze(-1).double()
            settled = out.get("settled").squeeze(-1)
            coll = out.get("collision").squeeze(-1)
            div = out.get("diverged").squeeze(-1)
            min_d = torch.where(alive, torch.minimum(min_d, d), min_d)
            streak = torch.where(alive, torch.maximum(streak, out.get("in_tol_steps").squeeze(-1)),
                                 streak)
            adj_any |= alive & out.get("collision_adjacent").squeeze(-1)
            non_any |= alive & out.get("collision_non_adjacent").squeeze(-1)
            final = torch.where(alive, d, final)
            x_final = torch.where(alive.unsqueeze(-1), out.get("state").double(), x_final)
            code = torch.where(settled, SETTLED, torch.where(coll, COLLISION,
                                                             torch.where(div, DIVERGED, TIMEOUT)))
            ended = alive & (settled | coll | div)
            outcome = torch.where(ended, code, outcome)
            settle_step = torch.where(alive & settled, torch.full_like(settle_step, t + 1),
                                      settle_step)
            alive &= ~ended  # as the engine's mask: an episode ends when it is done
        rec["outcome"].append(outcome.numpy())
        rec["settle_step"].append(settle_step.numpy())
        rec["final_dist"].append(final.numpy())
        rec["min_dist"].append(min_d.numpy())
        rec["x_final"].append(x_final.numpy())
        rec["adjacent"].append(adj_any.numpy())
        rec["non_adjacent"].append(non_any.numpy())
        rec["max_streak"].append(streak.numpy())
        rec["action_gap"].append((gap_sum / gap_n.clamp_min(1)).numpy() if label_fn is not None
                                 else np.full(B, np.nan))
        done_eps += B
    records = {k: np.concatenate(v) for k, v in rec.items()}
    o = records["outcome"]
    n = len(o)
    settled_steps = records["settle_step"][o == SETTLED]
    fd = 1e3 * records["final_dist"]
    return EvalResult(
        success=rate(int((o == SETTLED).sum()), n),
        collision=rate(int((o == COLLISION).sum()), n),
        collision_adjacent=rate(int(((o == COLLISION) & records["adjacent"]).sum()), n),
        collision_non_adjacent=rate(int(((o == COLLISION) & records["non_adjacent"]).sum()), n),
        divergence=rate(int((o == DIVERGED).sum()), n),
        mean_steps_to_settle=float(settled_steps.mean()) if len(settled_steps) else float("nan"),
        final_distance_mm={"median": float(np.median(fd)), "mean": float(fd.mean()),
                           "p90": float(np.percentile(fd, 90))},
        episodes=n, seed=int(seed), records=records)


def pooled(results) -> dict:
    """Pool EvalResults over seeds: success/collision rates with the pooled Wilson interval."""
    out = {}
    for key in ("success", "collision", "divergence"):
        k = sum(getattr(r, key)["k"] for r in results)
        n = sum(getattr(r, key)["n"] for r in results)
        out[key] = rate(k, n)
    return out
