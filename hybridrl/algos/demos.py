"""Demonstrations and labels: the teacher's rollouts on admitted goals (Algorithm 1, line 1),
the fresh-solve demonstrator with DART noise, and labelling of recorded states through the
labeller pool.

Two demonstrators (``algo.demo_labels``):

* the closed-loop teacher (``relabel`` / ``executed``): the MPC as it runs on the arm, its outer
  command held for Ts = 20 ms (4 env steps); its states are relabelled with fresh solves
  afterwards (``bc.relabel``) or keep the executed commands;
* the fresh-solve demonstrator (``fresh``, ``FreshTeacher``): the teacher's fresh outer solve at
  every env step, computed on the labeller pool for all envs of the batch at once (both cores),
  so that the executed action *is* the label and no second labelling pass is needed.  With
  ``algo.demo_noise`` = sigma > 0 the plant receives clip(a* + sigma_e n) with n ~ N(0, I) per
  step and sigma_e ~ U(0, sigma) per episode, while the label stays the clean a* (DART, Laskey
  et al. 2017): the demonstrations then cover the neighbourhood of the teacher's trajectories
  that a student's small errors lead into, labelled by the teacher itself.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch
from tensordict import TensorDict

from ..data import schema as S
from ..seeds import derive
from ..layouts import StateLayout
from .common import AdmittedGoalSampler, Context, rollout


class FreshTeacher:
    """Protocol policy: the teacher's fresh solve toward each env's canonical ``goal_q`` at every
    step, labelled through ``labeller`` (``hybridrl.teachers.labeller.Labeller``), split into
    ceil(B / workers) states per task.

    Envs whose episode has ended (the ``done`` flag seen so far) are not labelled (their action
    is ignored by the rollout).  A failed solve keeps the env's previous action (what the
    closed-loop MPC does: it holds its last command), is counted in ``failed`` and marked False
    in ``ok_log`` (one [B] mask per step since ``reset``), so that its state is not kept as a
    demonstration (``teacher_demos`` drops it).
    """

    action_mode = "normalized"

    def __init__(self, labeller, jacobian: bool = False):
        self.labeller = labeller
        self.jacobian = bool(jacobian)
        self.failed = 0
        self.solves = 0
        self.seconds = 0.0

    def reset(self, td) -> None:
        self.goal_q = td.get(S.GOAL_Q).double()
        B = self.goal_q.shape[0]
        self.dead = torch.zeros(B, dtype=torch.bool)
        self.last = torch.zeros(B, self.goal_q.shape[-1])
        self.goal_ok = torch.ones(B, dtype=torch.bool)
        self.ok_log = []
        self.jac_log = []

    @torch.no_grad()
    def act(self, td) -> torch.Tensor:
        done = td.get("done", None)
        if done is not None:
            self.dead |= done.reshape(-1).bool()
        live = (~self.dead).nonzero().flatten()
        step_ok = torch.ones(self.dead.shape[0], dtype=torch.bool)
        n2 = self.goal_q.shape[-1]  # 2N; a Jacobian row block is 2N x 4N
        step_jac = torch.zeros(self.dead.shape[0], 2 * n2 * n2) if self.jacobian else None
        if len(live):
            workers = max(1, int(getattr(self.labeller, "workers", 1)))
            res = self.labeller.label(td.get(S.STATE)[live].double(), self.goal_q[live],
                                      chunk_size=max(1, math.ceil(len(live) / workers)),
                                      jacobian=self.jacobian)
            a = torch.as_tensor(res.action, dtype=torch.float32)
            ok = torch.as_tensor(res.ok, dtype=torch.bool)
            self.failed += int((~ok).sum())
            self.solves += len(live)
            self.seconds += res.seconds
            self.last[live[ok]] = a[ok]
            step_ok[live[~ok]] = False
            if self.jacobian:
                step_jac[live] = torch.as_tensor(res.jac, dtype=torch.float32).flatten(1)
        self.ok_log.append(step_ok)
        if self.jacobian:
            self.jac_log.append(step_jac)
        return self.last.clone()


class DartNoise:
    """``noise(a) -> clip(a + sigma_e n, -1, 1)``, n ~ N(0, I) per step, sigma_e ~ U(0, sigma)
    drawn once per env (episode) of the batch.  sigma: the largest noise standard deviation, in
    normalized action units ([-1, 1] range)."""

    def __init__(self, sigma: float, batch: int, generator: torch.Generator):
        if not (isinstance(sigma, (int, float)) and 0 <= sigma <= 1):
            raise ValueError(f"algo.demo_noise={sigma!r} must be a number in [0, 1]")
        self.g = generator
        self.scale = float(sigma) * torch.rand(batch, 1, generator=generator)

    def __call__(self, a: torch.Tensor) -> torch.Tensor:
        n = torch.randn(a.shape, generator=self.g, dtype=torch.float32)
        return (a.float() + self.scale * n).clamp(-1.0, 1.0)


def keep_episodes(data: TensorDict, episodes) -> TensorDict:
    """Transitions of ``data`` whose ``episode`` is in ``episodes`` (iterable of ints)."""
    ep = data.get(S.EPISODE).squeeze(-1)
    keep = torch.isin(ep, torch.as_tensor(list(episodes), dtype=torch.int64))
    return data[keep]


def teacher_demos(ctx: Context, episodes: int, seed: int, batch: int, progress_desc="demos",
                  keep: str = "settled", episode_offset: int = 0, fresh: bool = False,
                  noise: float = 0.0, max_steps: int | None = None,
                  jacobian: bool = False) -> tuple[TensorDict, dict]:
    """Teacher rollouts on admitted goals (Algorithm 1, line 1).  keep: ``"settled"`` keeps
    settled episodes only (the paper), ``"all"`` keeps everything.  fresh: the fresh-solve
    demonstrator (``FreshTeacher`` on ``ctx.labeller``) instead of the closed-loop teacher;
    noise: DART's sigma (``DartNoise``; the labels stay clean); max_steps: a shorter episode
    budget for the demonstrations (default the env's); jacobian: the fresh demonstrator's labels
    carry their Jacobians (``schema.LABEL_JAC``).  -> (dataset, stats)."""
    if noise and not fresh:
        raise ValueError("algo.demo_noise > 0 needs algo.demo_labels=fresh (the closed-loop "
                         "teacher's held commands are no label of a perturbed state)")
    if fresh and ctx.estimator is not None:
        raise ValueError("algo.demo_labels=fresh does not support the estimator teacher "
                         "(teacher.estimator=true): use relabel")
    sampler = AdmittedGoalSampler(ctx.goal_sampler, ctx.teacher().canonicalize)
    parts, stats = [], {"episodes": 0, "settled": 0, "collision": 0, "transitions": 0}
    g = torch.Generator().manual_seed(derive("demo_noise", seed))
    if jacobian and not fresh:
        raise ValueError("algo.label_jacobian=true needs algo.demo_labels=fresh or relabel")
    fresh_pol = FreshTeacher(ctx.labeller, jacobian) if fresh else None
    done, k = 0, 0
    bar = ctx.progress(progress_desc, episodes)
    t0 = time.perf_counter()
    while done < episodes:
        B = min(batch, episodes - done)
        name, plant = ctx.plant(k)
        env = ctx.make_env(B, derive("demo_env", seed, k), goal_sampler=sampler, plant=plant)
        pol = fresh_pol if fresh else ctx.make_teacher()
        ro = rollout(env, pol, episodes_offset=episode_offset + done, round_index=0,
                     noise=DartNoise(noise, B, g) if noise else None, max_steps=max_steps)
        eps = np.arange(done, done + B) + episode_offset
        o = ro.outcome
        sel = eps[o["settled"] & o["goal_ok"]] if keep == "settled" else eps
        d = attach_d_hat(ctx, ro.data)
        if fresh:  # a failed fresh solve is no label: drop its state
            e = d.get(S.EPISODE).squeeze(-1) - (episode_offset + done)
            t = d.get(S.STEP).squeeze(-1)
            if jacobian:
                d.set(S.LABEL_JAC, torch.stack(fresh_pol.jac_log, 1)[e, t])
            d = d[torch.stack(fresh_pol.ok_log, 1)[e, t]]
        parts.append(keep_episodes(d, sel.tolist()))
        stats.setdefault("plants", {}).setdefault(name, 0)
        stats["plants"][name] += B
        stats["episodes"] += B
        stats["settled"] += int(o["settled"].sum())
        stats["collision"] += int(o["collision"].sum())
        done += B
        k += 1
        bar.update(B)
    bar.close()
    data = S.cat(parts) if parts else S.empty(ctx.make_env(1, 0).obs_dim, ctx.params.n)
    stats["transitions"] = int(data.batch_size[0])
    stats["seconds"] = time.perf_counter() - t0
    stats["goals_rejected"] = sampler.n_rejected
    stats["demonstrator"] = "fresh" if fresh else "closed_loop"
    if fresh:
        stats.update(noise=float(noise), failed_solves=fresh_pol.failed,
                     solves=fresh_pol.solves, label_seconds=fresh_pol.seconds,
                     labels_per_s=fresh_pol.solves / max(fresh_pol.seconds, 1e-9))
    return data, stats


def attach_d_hat(ctx: Context, data: TensorDict) -> TensorDict:
    """``data`` (whole episodes in time order, as ``rollout`` returns them) with ``d_hat``
    [M, 2N]: the gated estimator teacher's disturbance estimate at each state
    (``goal_labeller.estimator_trace``), when the teacher has one (``ctx.estimator``); else
    ``data`` unchanged.  Call before any strided subsampling."""
    if ctx.estimator is None or int(data.batch_size[0]) == 0:
        return data
    from ..teachers.goal_labeller import estimator_trace

    x = data.get(S.STATE).double()
    p = ctx.params
    q = StateLayout(p.n).take(x, "q")
    near = (data.get(S.ACHIEVED) - data.get(S.DESIRED)).norm(dim=-1) < ctx.estimator["gate_radius"]
    start = data.get(S.STEP).squeeze(-1) == 0
    d = estimator_trace(p, q, data.get(S.GOAL_Q).double(), near, start)
    data.set(S.D_HAT, d.float())
    return data


def label_states(ctx: Context, data, desc: str, jacobian: bool = False):
    """Label every state of ``data`` toward its ``goal_q`` through the labeller pool, in
    slices (for the progress bar); with the estimator teacher (``ctx.estimator``) each state's
    ``d_hat`` goes with it.  jacobian: also each label's Jacobian with respect to x_slow.
    -> (action [M, 2N] float32, ok [M] bool, seconds, worker restarts, jac [M, 8N^2] float32
    or None)."""
    x, qg = data.get(S.STATE).double(), data.get(S.GOAL_Q).double()
    dh = None
    if ctx.estimator is not None:
        if S.D_HAT not in data.keys():
            raise ValueError("the teacher has integral action (teacher.estimator=true) but the "
                             "dataset has no 'd_hat' (its estimate at each state): collect it "
                             "with this config, or label it without the estimator")
        dh = data.get(S.D_HAT).double()
    M = x.shape[0]
    lab = ctx.labeller
    step = max(1, int(getattr(lab, "chunk_size", 256)) * int(getattr(lab, "workers", 1)) * 4)
    acts, oks, jacs, secs, restarts = [], [], [], 0.0, 0
    bar = ctx.progress(desc, M)
    for i in range(0, M, step):
        res = lab.label(x[i:i + step], qg[i:i + step],
                        None if dh is None else dh[i:i + step], jacobian=jacobian)
        if jacobian:
            jacs.append(torch.as_tensor(res.jac, dtype=torch.float32).flatten(1))
        acts.append(torch.as_tensor(res.action, dtype=torch.float32))
        oks.append(torch.as_tensor(res.ok, dtype=torch.bool))
        secs += res.seconds
        restarts += res.restarts
        bar.update(len(res.ok))
        bar.set_postfix(labels_per_s=f"{len(res.ok) / max(res.seconds, 1e-9):.0f}")
    bar.close()
    n = ctx.params.n
    if not acts:
        return (torch.zeros(0, ctx.params.nq), torch.zeros(0, dtype=torch.bool), 0.0, 0,
                torch.zeros(0, 8 * n * n) if jacobian else None)
    return (torch.cat(acts), torch.cat(oks), secs, restarts,
            torch.cat(jacs) if jacobian else None)
