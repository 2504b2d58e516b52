"""SAC with hindsight relabelling on the goal env: the paper's model-free baseline (section
"Settled success metric": 46.8 % at N = 2).

TorchRL's ``SACLoss`` (two Q-nets, learned temperature, target Q-nets by ``SoftUpdate``) and
``HERReplayBuffer`` (``her_strategy`` "future" by default, ``her_ratio`` 0.8) over schema
transitions.  Collection: ``algo.envs`` parallel envs run a batch of whole episodes with the
stochastic actor (uniform random actions for the first ``init_random_frames``); the episodes
enter the buffer episode-contiguous (HER needs it); then ``utd`` gradient steps per collected
transition.  The actor is the same ``StudentActor`` the distillation uses (its Gaussian head
is SAC's policy; tanh(mu) is the exported deterministic action).

Observation options (paper, "Why model-free RL stalls"): ``env.obs_pressure=true`` appends
P / P_max; ``algo.goal_space=joint`` gives the networks q_goal instead of p_goal (the
observation's p_goal block replaced by the episode's sampled configuration) with a joint-space
reward r = -|W (q - q_goal)| / sqrt(2N) - 0.01 |a|^2 - 100 [collision or divergence]
(W: 1/pi on angles, 1/stroke on lengths), relabelled in joint space.

HER relabels ``desired_goal``; the policy input's goal block is rewritten from it after
sampling (``env.relabel_observation``) and the reward recomputed by ``env.relabel_reward``.
The +10 settle bonus and the episode's end depend on the in-tolerance streak under the new goal,
which one transition does not determine: with ``algo.her_settle=exact`` (default) every stored
transition carries ``next/achieved_window`` (the achieved goals of its episode's last
``env.settle_steps`` steps, ``settle_window``), from which ``SettleRelabel`` decides whether the
relabelled transition settles, adds the bonus and rewrites ``terminated``/``done`` (a
transition that settled its own goal bootstraps under a goal it did not settle, and one that
dwelt at a point terminates under that point as goal).  ``none``: no bonus, the stored flags.

Run directory: ``checkpoints/sac.pt`` (actor, critics, optimizers, buffer as a schema dataset
``data/replay``, frame counter; written atomically after every collection batch, so ``resume``
continues from the last completed batch).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from ..config import train_config
from ..data import schema as S
from ..seeds import derive
from ..policy import GOAL_ERROR_DIM, StudentActor, save_checkpoint
from . import common as C
from .runfiles import RunState
from .fitting import autocast, resolve_precision


class GaussianParams(nn.Module):
    """StudentActor -> (loc, scale) for TorchRL's TanhNormal, float32 (the head outside
    autocast: ``StudentActor.dist_params(fp32_head=True)``)."""

    def __init__(self, actor: StudentActor):
        super().__init__()
        self.actor = actor

    def forward(self, obs):
        mu, log_std = self.actor.dist_params(obs, fp32_head=True)
        return mu, log_std.exp()


class QNet(nn.Module):
    """Q(o, a): an MLP whose hidden layers may run under bf16 autocast and whose output layer
    always runs in float32.  A bf16 Q-value of about -30 is rounded to steps of 0.125, coarser
    than the per-step reward differences near the goal (about 0.03), and the TD targets
    r + gamma Q' would inherit that noise.

    features: optional ``StudentActor`` whose input encoding and normalization
    (``encode_obs``, ``obs_mean``, ``obs_std``) the critic applies to o as well, so that both
    networks see the same features (the goal error, the task's scales).  It is held outside the
    module tree (its parameters stay the actor's, not the critic's), and its buffers are read
    at call time, so they may be set or loaded after the loss is built.
    """

    def __init__(self, obs_dim, act_dim, widths, features: StudentActor | None = None):
        super().__init__()
        self._features = [features] if features is not None else []
        in_dim = features.enc_dim if features is not None else obs_dim
        self.mlp = MLP(in_features=in_dim + act_dim, out_features=1, num_cells=list(widths),
                       activation_class=nn.ReLU)

    def forward(self, obs, action):
        if self._features:
            f = self._features[0]
            obs = (f.encode_obs(obs) - f.obs_mean) / f.obs_std
        x = torch.cat([obs, action], -1)
        *body, head = self.mlp
        for m in body:
            x = m(x)
        with torch.autocast(x.device.type, enabled=False):
            return head(x.float())


def set_task_normalization(actor: StudentActor, data: TensorDict, env,
                           goal_input: "GoalInput | None" = None, min_std: float = 1e-3) -> dict:
    """The networks' input normalization from the task's scales (``algo.obs_norm=task``).

    data: [M] stored transitions (exploration data, whose ``desired_goal`` and ``goal_q`` are
    draws of the task's goal distribution).  Positions take the task's spread: the joint angles
    and bellows lengths of x_slow the mean/std of ``goal_q``, and p_ee and p_goal both the
    mean/std of the goals (one affine map for both blocks keeps their difference, the goal
    error, a difference of the normalized inputs).  Velocities (and P / P_max, the history
    frames) take the data's own mean/std; the ``goal_error`` features are scaled by the goals'
    spread (the raw error) and left as they are (its tanh).  Without this the critic and actor
    get metres-scale inputs, where a 10 mm goal error is an input change of 0.01.
    With ``goal_input.space == "joint"`` (q_goal replaces p_goal in the input) every input
    takes the data's mean/std.
    Returns the statistics {mean, std} [enc_dim] written to ``actor.obs_mean``/``obs_std``.
    """
    if goal_input is not None and goal_input.space == "joint":
        actor.set_normalization(goal_input(data.get(S.OBS), data.get(S.GOAL_Q)), min_std)
        return {"mean": actor.obs_mean.clone(), "std": actor.obs_std.clone()}
    obs = data.get(S.OBS).to(actor.obs_mean.dtype)
    e = actor.encode_obs(obs)
    mean, std = e.mean(0), e.std(0)
    g = data.get(S.DESIRED).to(mean.dtype)
    gm, gs = g.mean(0), g.std(0)
    q = data.get(S.GOAL_Q).to(mean.dtype)
    lay = env.obs_layout
    if actor.encode == "none" and not env.obs_sincos:  # q [theta_i, L_i] inside x_slow
        for j, k in enumerate(lay.x_slow_q):
            mean[lay.x_slow.start + k], std[lay.x_slow.start + k] = q[:, j].mean(), q[:, j].std()
    # the encoded input's offset of the blocks after x_slow: sincos adds N dims
    off = actor.enc_dim - actor.obs_dim - (GOAL_ERROR_DIM if actor.goal_error else 0)
    for blk in ("p_ee", "p_goal"):
        sl = slice(lay[blk].start + off, lay[blk].stop + off)
        mean[sl], std[sl] = gm, gs
    if actor.goal_error:
        k = actor.enc_dim - GOAL_ERROR_DIM
        mean[k:], std[k:] = 0.0, 1.0
        std[k:k + 3] = gs
    std = std.clamp_min(min_std)
    actor.obs_mean.copy_(mean)
    actor.obs_std.copy_(std)
    return {"mean": mean, "std": std}


class GoalInput:
    """Builds the networks' input from a transition (task or joint goal space)."""

    def __init__(self, env, goal_space: str):
        if goal_space not in ("task", "joint"):
            raise ValueError(f"algo.goal_space={goal_space!r}; allowed: 'task', 'joint'")
        self.env, self.space = env, goal_space
        sl = env.obs_layout["p_goal"]
        self.lo, self.hi = sl.start, sl.stop
        self.dim = env.obs_dim if goal_space == "task" else env.obs_dim - 3 + env.params.nq

    def __call__(self, obs, goal):
        if self.space == "task":
            return self.env.relabel_observation(obs, goal)
        return torch.cat([obs[..., :self.lo], obs[..., self.hi:], goal.to(obs.dtype)], -1)


def joint_q(env, state):
    """q [..., 2N] of plant states [..., 6N]."""
    return env.state_layout.take(state, "q")


def joint_reward(env, td):
    """Joint-space reward of stored transitions under ``td["desired_goal"]`` (= a q_goal)."""
    p = env.params
    q = joint_q(env, td.get(("next", "state")))
    w = torch.tensor([1 / math.pi, 1 / (p.L_max - p.L_rest)] * p.n, dtype=q.dtype)
    dist = ((q - td.get("desired_goal").to(q.dtype)) * w).norm(dim=-1, keepdim=True) / math.sqrt(p.nq)
    a = td.get("action").clamp(-1, 1)
    failed = td.get(("next", "collision")) | td.get(("next", "diverged"))
    return -dist - 0.01 * (a * a).sum(-1, keepdim=True) - 100.0 * failed.to(dist.dtype)


def to_joint_goals(env, data: TensorDict) -> TensorDict:
    """Rewrite a schema dataset for joint-space goals: achieved := q, desired := goal_q."""
    d = data.clone()
    d.set(S.ACHIEVED, joint_q(env, d.get(S.STATE)))
    d.set(S.DESIRED, d.get(S.GOAL_Q).clone())
    d.set(("next", S.ACHIEVED), joint_q(env, d.get(("next", S.STATE))))
    d.set(("next", S.DESIRED), d.get(S.GOAL_Q).clone())
    d.set(("next", S.REWARD), joint_reward(env, d))
    return d


WINDOW = (S.NEXT, "achieved_window")


def settle_window(data: TensorDict, k: int) -> torch.Tensor:
    """The achieved goals of the last ``k`` steps of each transition's episode.

    data: [M] episode-contiguous transitions with ``step`` (index within the episode) and
    ``next/achieved_goal`` -> [M, k, 3], lag 0 (this transition's next achieved goal) first;
    NaN where the lag reaches before the episode's start (a NaN distance is never inside the
    tolerance).  Raises ValueError if the steps are not contiguous.
    """
    step = data.get(S.STEP).reshape(-1)
    ach = data.get((S.NEXT, S.ACHIEVED))
    M = step.shape[0]
    if M and bool(((step[1:] != step[:-1] + 1) & (step[1:] != 0)).any()):
        raise ValueError("settle_window needs episode-contiguous transitions (step 0, 1, 2, ..)")
    lags = torch.arange(k)
    idx = (torch.arange(M).unsqueeze(1) - lags).clamp_min(0)
    w = ach[idx]
    return w.masked_fill((step.unsqueeze(1) < lags).unsqueeze(-1), float("nan"))


class SettleRelabel:
    """HER ``reward_fn`` with the settle bonus and the episode's end under the new goal.

    TorchRL's ``HERReplayBuffer`` calls it on the relabelled part of a sampled batch (a view
    of the batch, unlocked) and stores the returned reward; the settled/terminated/done flags
    are written here in place, because the buffer recomputes only the reward.  The transition
    settles the new goal g if all of its ``next/achieved_window`` lies within ``env.tol`` of g
    (the env's rule: ``settle_steps`` consecutive steps inside the tolerance).
    """

    def __init__(self, env):
        self.env = env

    def __call__(self, td):
        env, nxt = self.env, td.get(S.NEXT)
        g = td.get(S.DESIRED)
        w = nxt.get("achieved_window", None)
        if w is None:
            raise KeyError("her_settle=exact needs next/achieved_window in the stored transitions "
                           "(set it with settle_window before rb.extend), or algo.her_settle=none")
        settled = ((w - g.unsqueeze(-2).to(w.dtype)).norm(dim=-1) < env.tol).all(-1, keepdim=True)
        term = settled | nxt.get("collision") | nxt.get("diverged")
        trunc = (td.get(S.STEP) + 1 >= env.max_steps) & ~term
        nxt.set_("settled", settled)
        nxt.set_(S.TERMINATED, term)
        nxt.set_(S.TRUNCATED, trunc)
        nxt.set_(S.DONE, term | trunc)
        return env.relabel_reward(td, settled)


class SACAgent:
    """Actor, twin critics, SACLoss, optimizers and target updates (TorchRL)."""

    def __init__(self, cfg, ctx: C.Context, in_dim: int, actor: StudentActor | None = None):
        cfg = train_config(cfg)
        a = cfg.algo
        n = ctx.params.n
        self.actor = actor if actor is not None else C.new_student(cfg, in_dim, n)
        spec = Bounded(low=-torch.ones(2 * n), high=torch.ones(2 * n), shape=(2 * n,))
        mod = TensorDictModule(GaussianParams(self.actor), in_keys=["observation"],
                               out_keys=["loc", "scale"])
        self.policy = ProbabilisticActor(mod, in_keys=["loc", "scale"], spec=spec,
                                         distribution_class=TanhNormal, return_log_prob=False)
        # obs_norm=task (SAC + HER: set by normalize_once) or actor (fine-tuning: the cloned
        # actor's own BC normalization): the critic sees the actor's normalized features
        feats = self.actor if a.obs_norm in ("task", "actor") else None
        q = ValueOperator(QNet(in_dim, 2 * n, a.critic_widths, features=feats),
                          in_keys=["observation", "action"])
        self.loss = SACLoss(self.policy, q, num_qvalue_nets=2, loss_function="l2",
                            alpha_init=float(a.alpha_init), action_spec=spec)
        self.loss.make_value_estimator(gamma=float(a.gamma))
        self.target = SoftUpdate(self.loss, tau=float(a.tau))
        lr = float(a.lr)
        self.opt_actor = torch.optim.Adam(self.loss.actor_network_params.values(True, True), lr=lr)
        self.opt_q = torch.optim.Adam(self.loss.qvalue_network_params.values(True, True), lr=lr)
        self.opt_alpha = torch.optim.Adam([self.loss.log_alpha], lr=lr)

    def update(self, batch: TensorDict, train_actor: bool = True, precision: str = "fp32") -> dict:
        """One gradient step on ``batch``; ``precision="bf16"``: the losses' forward under bf16
        autocast (the GEMMs on the CPU's AMX tiles), weights, Adam state and backward in fp32."""
        with autocast(precision, torch.device("cpu")):
            out = self.loss(batch)
        self.opt_q.zero_grad(set_to_none=True)
        self.opt_actor.zero_grad(set_to_none=True)
        self.opt_alpha.zero_grad(set_to_none=True)
        if train_actor:
            (out["loss_qvalue"] + out["loss_actor"] + out["loss_alpha"]).backward()
            self.opt_actor.step()
            self.opt_alpha.step()
        else:
            out["loss_qvalue"].backward()
        self.opt_q.step()
        self.target.step()
        return {k: float(out[k].detach()) for k in ("loss_qvalue", "loss_actor", "loss_alpha",
                                                    "alpha", "entropy")}

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "opt_actor": self.opt_actor.state_dict(),
                "opt_q": self.opt_q.state_dict(), "opt_alpha": self.opt_alpha.state_dict()}

    def load_state_dict(self, sd: dict) -> None:
        self.loss.load_state_dict(sd["loss"])
        self.opt_actor.load_state_dict(sd["opt_actor"])
        self.opt_q.load_state_dict(sd["opt_q"])
        self.opt_alpha.load_state_dict(sd["opt_alpha"])


class ExplorePolicy:
    """Protocol policy: SAC's stochastic action (or uniform random before learning starts)."""

    action_mode = "normalized"

    def __init__(self, actor: StudentActor, goal_input: GoalInput, random: bool, gen):
        self.actor, self.inp, self.random, self.gen = actor, goal_input, random, gen

    def reset(self, td):
        self.goal = td.get("goal_q") if self.inp.space == "joint" else td.get("desired_goal")

    @torch.no_grad()
    def act(self, td):
        obs = td.get("observation").float()
        B = obs.shape[0]
        if self.random:
            return torch.rand(B, self.actor.act_dim, generator=self.gen) * 2 - 1
        mu, log_std = self.actor.dist_params(self.inp(obs, self.goal.float()))
        eps = torch.randn(mu.shape, generator=self.gen)
        return torch.tanh(mu + log_std.exp() * eps)


class JointGoalPolicy:
    """Protocol policy of a joint-goal actor (deterministic): q_goal from the env's goal_q."""

    action_mode = "normalized"

    def __init__(self, actor, goal_input):
        self.actor, self.inp = actor, goal_input

    def reset(self, td):
        self.goal = td.get("goal_q").float()

    @torch.no_grad()
    def act(self, td):
        return self.actor(self.inp(td.get("observation").float(), self.goal))


def prepare_batch(batch: TensorDict, goal_input: GoalInput, dwell_bonus: float = 0.0,
                  tol: float = 0.010) -> TensorDict:
    """Rewrite the policy inputs from the (possibly relabelled) desired goal; optional
    training-only dwell bonus on the reward."""
    g = batch.get(S.DESIRED)
    batch.set(S.OBS, goal_input(batch.get(S.OBS), g))
    batch.set(("next", S.OBS), goal_input(batch.get(("next", S.OBS)), g))
    if dwell_bonus:
        d = (batch.get(("next", S.ACHIEVED)) - g).norm(dim=-1, keepdim=True)
        r = batch.get(("next", S.REWARD))
        batch.set(("next", S.REWARD), r + float(dwell_bonus) * (d < tol).to(r.dtype))
    return batch.select(S.OBS, S.ACTION, ("next", S.OBS), ("next", S.REWARD), ("next", S.DONE),
                        ("next", S.TERMINATED))


def store_episodes(rb, env, goal_input: GoalInput, data: TensorDict) -> TensorDict:
    """Whole episodes [M] into the replay buffer, in the form its relabelling reads (joint
    goals, or the settle window for ``SettleRelabel``); returns what was stored."""
    if goal_input.space == "joint":
        data = to_joint_goals(env, data)
    elif isinstance(getattr(rb, "reward_fn", None), SettleRelabel):
        data.set(WINDOW, settle_window(data, env.settle_steps))
    rb.extend(data)
    return data


def normalize_once(cfg, st: dict, agent: SACAgent, rb, env, goal_input: GoalInput) -> None:
    """``algo.obs_norm=task``: set the input normalization from the buffer before the first
    update (recorded in the run state ``st``, so a resumed run keeps its loaded statistics)."""
    if train_config(cfg).algo.obs_norm == "task" and not st.get("obs_norm_set"):
        set_task_normalization(agent.actor, rb.storage[:len(rb)], env, goal_input)
        st["obs_norm_set"] = True


def train_online(cfg, ctx: C.Context, agent: SACAgent, goal_input: GoalInput, rb,
                 tag: str, warmup_updates: int = 0, dwell_bonus: float = 0.0,
                 random_frames: int = 0) -> dict:
    """Collect-then-update loop shared by SAC + HER and SAC fine-tuning (resumable per
    collection batch).  Returns the training history summary."""
    cfg = train_config(cfg)
    a = cfg.algo
    run_dir = Path(ctx.run_dir)
    ck = run_dir / "checkpoints" / f"{tag}_state.pt"
    run_state = RunState(ck, actor=agent.actor, agent=agent)
    st, saved = run_state.load({"frames": 0, "updates": 0, "episodes": 0, "batches": 0,
                                "history": []}, ctx.resume)
    if saved:
        rb.extend(S.load_dataset(run_dir / "data" / f"{tag}_replay"))
    frames, B = int(a.frames), int(a.envs)
    bs, utd = int(a.batch_size), float(a.utd)
    gen = torch.Generator().manual_seed(derive("sac_explore", cfg.seed))
    torch.manual_seed(derive("sac_torch", cfg.seed, st["batches"]))
    bar = ctx.progress(f"{tag} frames", frames)
    bar.update(st["frames"])
    while st["frames"] < frames:
        k = st["batches"]
        env = ctx.make_env(B, derive("sac_env", cfg.seed, k))
        pol = ExplorePolicy(agent.actor, goal_input, st["frames"] < random_frames, gen)
        ro = C.rollout(env, pol, episodes_offset=st["episodes"], round_index=-1)
        data = store_episodes(rb, env, goal_input, ro.data)
        n_new = int(data.batch_size[0])
        ep_return = float(data.get(("next", S.REWARD)).sum()) / B
        st["frames"] += n_new
        st["episodes"] += B
        st["batches"] += 1
        losses = []
        n_upd = max(1, int(utd * n_new)) if len(rb) >= bs else 0
        if n_upd:
            normalize_once(cfg, st, agent, rb, env, goal_input)
        frozen = 0
        for _ in range(n_upd):
            batch = prepare_batch(rb.sample(bs), goal_input, dwell_bonus)
            train_actor = st["updates"] >= warmup_updates
            losses.append(agent.update(batch, train_actor=train_actor))
            frozen += int(not train_actor)
            st["updates"] += 1
        rec = {"frames": st["frames"], "episode_return": ep_return,
               "collect_success": float(ro.outcome["settled"].mean()),
               "collect_collision": float(ro.outcome["collision"].mean()),
               "frozen_updates": frozen, "updates": n_upd}
        if losses:
            for key in losses[0]:
                rec[key] = float(np.mean([l[key] for l in losses]))
        st["history"].append(rec)
        for key, v in rec.items():
            if isinstance(v, (int, float)):
                ctx.log(f"{tag}/{key}", v, st["frames"])
        S.save_buffer(rb, run_dir / "data" / f"{tag}_replay")
        run_state.save(st)
        bar.update(n_new)
    bar.close()
    last = st["history"][-1] if st["history"] else {}
    return {"frames": st["frames"], "updates": st["updates"], "episodes": st["episodes"],
            "last": last, "first": st["history"][0] if st["history"] else {}}


class EpisodeStager:
    """The running episodes of ``B`` auto-resetting envs, staged per env until they end.

    ``HERReplayBuffer`` finds episodes from the ``("next", "done")`` flags of a 1-D storage, so
    an episode must enter it whole and in order; the envs of a batch end their episodes at
    different steps.  Each step's transitions [B] are written at every env's step index of a
    [B, T] tensordict; ``add`` returns the episodes that ended at this step, episode-contiguous
    (env-major, time-ordered), and their lengths.
    """

    def __init__(self, rec: TensorDict, T: int):
        B = rec.batch_size[0]
        self.T = int(T)
        self.t = torch.zeros(B, dtype=torch.long)
        rec = rec.clone(False)
        rec.set(S.STEP, self.t.unsqueeze(-1))
        self.buf = rec.unsqueeze(1).expand(B, self.T).clone().zero_()
        self.rows = torch.arange(B)
        self.cols = torch.arange(self.T)

    def add(self, rec: TensorDict, done: torch.Tensor):
        """rec: [B] transitions, done: [B] bool -> (episodes [M] or None, lengths [F])."""
        if bool((self.t >= self.T).any()):
            raise RuntimeError(f"an episode ran past T = {self.T} steps without done")
        rec = rec.clone(False)
        rec.set(S.STEP, self.t.unsqueeze(-1))  # the step's index within its episode
        self.buf[self.rows, self.t] = rec
        self.t += 1
        fin = done.nonzero().flatten()
        if fin.numel() == 0:
            return None, fin
        lengths = self.t[fin].clone()
        flat = self.buf[fin][self.cols.unsqueeze(0) < lengths.unsqueeze(1)]
        self.t[fin] = 0
        return flat, lengths


def _transition(td: TensorDict, a: torch.Tensor, nxt: TensorDict) -> TensorDict:
    """``common.transition`` of one batched step (the action is its own label), schema
    floats in float32."""
    f = lambda x: x.float() if x.is_floating_point() else x  # noqa: E731
    return C.transition(td, a, a, nxt).apply(f)


def train_stream(cfg, ctx: C.Context, agent: SACAgent, goal_input: GoalInput, rb,
                 tag: str, random_frames: int = 0, warmup_updates: int = 0,
                 dwell_bonus: float = 0.0) -> dict:
    """SAC + HER on ``algo.envs`` auto-resetting envs stepped in lock-step (``algo.collect=
    stream``, in the style of FastTD3 and parallel Q-learning: thousands of envs, a few large
    updates per env step).

    Every batched step: the stochastic actor acts for all envs (uniform random for the first
    ``random_frames`` frames), the env steps and resets the envs that ended
    (``step_and_maybe_reset``); finished episodes enter the HER buffer whole (``EpisodeStager``)
    every ``algo.flush_every`` steps; ``algo.updates_per_step`` gradient steps of
    ``algo.batch_size`` follow each batched step (fractional: accumulated), at
    ``algo.precision``.  Every ``algo.eval_every`` frames the deterministic actor is scored on
    ``algo.eval_episodes`` goals of a fixed training-side seed (the learning curve: settled
    success vs frames, in TensorBoard and the returned history).  A checkpoint (actor, agent,
    counters, buffer) is written every ``algo.checkpoint_every`` frames; ``resume`` continues
    from it with fresh episodes (the running ones are not saved).  ``algo.keep_best``: the
    returned actor is the one of the best learning-curve point (ties: the earliest), not the
    last (SAC's deterministic success can fall back after a peak).  ``warmup_updates``: the
    first updates train the critics only, the actor frozen (fine-tuning a cloned actor);
    ``dwell_bonus``: a training-only reward per step inside 10 mm (``prepare_batch``).
    """
    import time

    cfg = train_config(cfg)
    a = cfg.algo
    run_dir = Path(ctx.run_dir)
    ck = run_dir / "checkpoints" / f"{tag}_state.pt"
    st = {"frames": 0, "updates": 0, "episodes": 0, "history": [], "curve": [],
          "wall_s": 0.0, "next_eval": 0, "next_ck": int(cfg.algo.checkpoint_every)}
    keep_best = a.keep_best and int(a.eval_every) > 0
    best = {"state": None}  # the actor at the best learning-curve point (keep_best)
    run_state = RunState(ck, actor=agent.actor, agent=agent)
    st, saved = run_state.load(st, ctx.resume)
    if saved:
        best["state"] = saved.get("best_actor")
        rb.extend(S.load_dataset(run_dir / "data" / f"{tag}_replay"))
    frames, B = int(a.frames), int(a.envs)
    bs, ups = int(a.batch_size), float(a.updates_per_step)
    flush_every, eval_every = int(a.flush_every), int(a.eval_every)
    ck_every = int(a.checkpoint_every)
    precision = resolve_precision(a.precision, torch.device("cpu"))
    gen = torch.Generator().manual_seed(derive("sac_explore", cfg.seed, st["frames"]))
    torch.manual_seed(derive("sac_torch", cfg.seed, st["frames"]))
    env = ctx.make_env(B, derive("sac_env", cfg.seed, st["episodes"]))
    td = env.reset()
    # desynchronize the envs' first episodes (their step counters start spread over
    # [0, max_steps)), so that truncations, and the buffer's inflow, do not come in bursts
    k0 = td.get("episode_step")
    td.set("episode_step", torch.randint(0, env.max_steps, k0.shape, generator=gen).to(k0.dtype))
    pol = ExplorePolicy(agent.actor, goal_input, True, gen)
    stager, pending, credit, since_flush = None, [], 0.0, 0
    window = {"frames": 0, "updates": 0, "t": time.perf_counter(), "settled": 0, "collision": 0,
              "episodes": 0, "losses": []}
    bar = ctx.progress(f"{tag} frames", frames)
    bar.update(st["frames"])

    def evaluate_now():
        r = C.eval_student(ctx, agent.actor, int(a.eval_episodes), int(a.eval_seed),
                           batch=int(a.eval_episodes))
        pt = {"frames": st["frames"], "success": r["success"]["rate"],
              "collision": r["collision"]["rate"], "wall_s": round(st["wall_s"], 1)}
        st["curve"].append(pt)
        ctx.log(f"{tag}/eval_success", pt["success"], st["frames"])
        ctx.log(f"{tag}/eval_collision", pt["collision"], st["frames"])
        if keep_best and (best["state"] is None or pt["success"] > st["best"]["success"]):
            st["best"] = dict(pt)
            best["state"] = {k: v.detach().clone() for k, v in agent.actor.state_dict().items()}

    t_last = time.perf_counter()
    while st["frames"] < frames:
        if eval_every and st["frames"] >= st["next_eval"]:
            evaluate_now()
            st["next_eval"] = st["frames"] + eval_every
            t_last = time.perf_counter()  # evaluation time is not training time
        pol.random = st["frames"] < random_frames
        pol.reset(td)  # the goal of each env as it is now (after resets)
        act = pol.act(td).to(env.dtype)
        td.set("action", act)
        out, td_next = env.step_and_maybe_reset(td)
        nxt = out.get("next")
        rec = _transition(out, act, nxt)
        if stager is None:
            stager = EpisodeStager(rec, env.max_steps)
        done = nxt.get("done").reshape(B)
        eps, _ = stager.add(rec, done)
        if eps is not None:
            pending.append(eps)
            window["episodes"] += int(done.sum())
            window["settled"] += int((nxt.get("settled").reshape(B) & done).sum())
            window["collision"] += int((nxt.get("collision").reshape(B) & done).sum())
        st["frames"] += B
        window["frames"] += B
        td = td_next
        since_flush += 1
        if pending and (since_flush >= flush_every or st["frames"] >= frames):
            since_flush = 0
            data = torch.cat(pending)
            pending = []
            n_ep = int(data.get(("next", S.DONE)).sum())
            d = data.get(("next", S.DONE)).long()
            data.set(S.EPISODE, st["episodes"] + torch.cumsum(d, 0) - d)
            data.set(S.ROUND, torch.full_like(d, -1))
            data.set(S.WEIGHT, torch.ones(d.shape))
            st["episodes"] += n_ep
            store_episodes(rb, env, goal_input, data)
        if len(rb) >= bs:
            normalize_once(cfg, st, agent, rb, env, goal_input)
            credit += ups
            while credit >= 1.0:
                batch = prepare_batch(rb.sample(bs), goal_input, dwell_bonus)
                train_actor = st["updates"] >= warmup_updates
                window["losses"].append(agent.update(batch, train_actor=train_actor,
                                                     precision=precision))
                st["frozen_updates"] = st.get("frozen_updates", 0) + int(not train_actor)
                st["updates"] += 1
                window["updates"] += 1
                credit -= 1.0
        now = time.perf_counter()
        st["wall_s"] += now - t_last
        t_last = now
        bar.update(B)
        if window["frames"] >= int(a.log_every) or st["frames"] >= frames:
            dt = max(now - window["t"], 1e-9)
            rec_log = {"frames": st["frames"], "frames_per_s": window["frames"] / dt,
                       "updates_per_s": window["updates"] / dt,
                       "collect_success": window["settled"] / max(window["episodes"], 1),
                       "collect_collision": window["collision"] / max(window["episodes"], 1),
                       "updates": st["updates"]}
            if window["losses"]:
                for key in window["losses"][0]:
                    rec_log[key] = float(np.mean([l[key] for l in window["losses"]]))
            st["history"].append(rec_log)
            for key, v in rec_log.items():
                ctx.log(f"{tag}/{key}", v, st["frames"])
            window = {"frames": 0, "updates": 0, "t": time.perf_counter(), "settled": 0,
                      "collision": 0, "episodes": 0, "losses": []}
        if ck_every and st["frames"] >= st["next_ck"] and st["frames"] < frames and len(rb):
            st["next_ck"] = st["frames"] + ck_every
            S.save_buffer(rb, run_dir / "data" / f"{tag}_replay")
            run_state.save(st, best_actor=best["state"])
            t_last = time.perf_counter()
    bar.close()
    if eval_every:
        evaluate_now()
    if len(rb):
        S.save_buffer(rb, run_dir / "data" / f"{tag}_replay")
    run_state.save(st, best_actor=best["state"])
    if keep_best and best["state"] is not None:
        # the returned (evaluated, exported) actor is the one of the best curve point: the
        # curve's goals come from a training-side seed, never from budget.eval_seeds
        agent.actor.load_state_dict(best["state"])
    hist = st["history"]
    return {"frames": st["frames"], "updates": st["updates"], "episodes": st["episodes"],
            "frozen_updates": st.get("frozen_updates", 0),
            "wall_s": round(st["wall_s"], 1), "precision": precision, "collect": "stream",
            "frames_per_s": st["frames"] / max(st["wall_s"], 1e-9),
            "updates_per_s": st["updates"] / max(st["wall_s"], 1e-9),
            "utd": st["updates"] / max(st["frames"], 1), "curve": st["curve"],
            "history": hist, "last": hist[-1] if hist else {}, "first": hist[0] if hist else {},
            "kept": st.get("best") if keep_best else "last"}


def make_her_buffer(cfg, env, goal_input: GoalInput, her: bool = True):
    """The replay buffer (``algo.buffer_size``), with HER (``algo.her_*``) when ``her``."""
    cfg = train_config(cfg)
    a = cfg.algo
    if not her:  # SAC fine-tuning: a plain buffer (its config has no her_* keys)
        return S.make_buffer(int(a.buffer_size), her=None)
    if goal_input.space == "joint":
        rf = lambda td: joint_reward(env, td)  # noqa: E731
    elif a.her_settle == "exact":
        rf = SettleRelabel(env)
    else:
        rf = lambda td: env.relabel_reward(td)  # noqa: E731
    kw = dict(reward_fn=rf, her_ratio=float(a.her_ratio), strategy=a.her_strategy,
              achieved_goal_key=("next", S.ACHIEVED))
    return S.make_buffer(int(a.buffer_size), her=kw)


def run(cfg, ctx: C.Context) -> dict:
    cfg = train_config(cfg)
    a = cfg.algo
    env = ctx.make_env(1, 0)
    gi = GoalInput(env, a.goal_space)
    torch.manual_seed(int(cfg.seed))
    agent = SACAgent(cfg, ctx, gi.dim)
    rb = make_her_buffer(cfg, env, gi)
    train = train_stream if a.collect == "stream" else train_online
    hist = train(cfg, ctx, agent, gi, rb, "sac_her",
                 random_frames=int(a.init_random_frames))
    actor = agent.actor.eval()
    ck = Path(ctx.run_dir) / "checkpoints" / "sac_her.pt"
    save_checkpoint(actor, ck, {"goal_space": gi.space})
    out = {"actor": actor, "training": hist, "checkpoint": str(ck),
           "dataset": str(Path(ctx.run_dir) / "data" / "sac_her_replay")}
    if gi.space == "joint":
        # the student's input is not the env's observation: evaluate here, export as is
        out["actor"] = actor
        out["joint_goal_eval"] = C.eval_student(ctx, JointGoalPolicy(actor, gi),
                                                int(cfg.budget.eval_episodes),
                                                int(cfg.budget.eval_seeds[0]))
        out["policy_wrapper"] = "joint"
    return out


__all__ = ["EpisodeStager", "GoalInput", "JointGoalPolicy", "QNet", "SACAgent", "SettleRelabel",
           "make_her_buffer", "prepare_batch", "run", "set_task_normalization", "settle_window",
           "train_online", "train_stream"]
