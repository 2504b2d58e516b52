"""SAC fine-tuning from a cloned actor (paper, "Placed labels close half the gap": the reward
rose from -594 to -51 per episode while settled success fell to 14-15 %).

The actor starts from ``algo.actor_in`` (a student checkpoint, e.g. a DAgger run's
``checkpoints/round_k.pt``, or an exported ``.onnx`` such as ``models/n2_dagger_student.onnx``;
if null, a BC fit on ``algo.dataset_in`` or on fresh teacher demonstrations).  The replay buffer
is seeded with ``algo.dataset_in`` (any schema dataset, e.g. a DAgger aggregate) when given.  The fresh critics are warmed up for ``algo.warmup_updates``
gradient steps with the actor frozen, then the actor is unfrozen (TorchRL ``SACLoss``, same
machinery as ``sac_her``).  ``algo.init_log_std`` (default -3) resets the cloned actor's
exploration noise (``set_log_std``).  ``algo.dwell_bonus`` adds a training-only reward per step inside
10 mm (the protocol's evaluation never sees it).  ``algo.obs_norm=actor`` (default): the critic
applies the cloned actor's input normalization.  ``algo.collect=stream``: the lock-step loop of
SAC + HER (``train_stream``: many envs, large-batch updates, a learning curve whose first point is
the cloned actor), else the episode loop (``train_online``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from ..config import DemoConfig, TrainConfig, train_config
from ..data import schema as S
from ..policy import actor_from_onnx, load_checkpoint, save_checkpoint
from . import bc
from . import common as C
from .sac_her import GoalInput, SACAgent, make_her_buffer, train_online, train_stream


# the BC fit of a run without ``algo.actor_in``: on ``algo.dataset_in`` (null: fresh teacher
# demonstrations kept by ``algo.demo_keep``), the demonstrations relabelled by fresh solves, no
# label Jacobians, no noise: the fine-tuning runs of docs/results.md (RQ6)
BC_PHASE = dict(name="bc", demo_labels="relabel", label_jacobian=False, demo_noise=None)


def bc_config(cfg: TrainConfig) -> TrainConfig:
    """The BC phase's config: ``cfg`` with ``algo`` the ``DemoConfig`` of ``BC_PHASE``."""
    a = cfg.algo
    return dataclasses.replace(cfg, algo=DemoConfig(**BC_PHASE, dataset_in=a.dataset_in,
                                                    demo_keep=a.demo_keep))


def cloned_actor(cfg, ctx: C.Context):
    """The actor to fine-tune: ``algo.actor_in`` or a BC fit.  -> (actor, source)."""
    cfg = train_config(cfg)
    src = cfg.algo.actor_in
    if src and Path(src).suffix == ".onnx":  # an exported student (its weights, no code)
        actor, _ = actor_from_onnx(src)
        return actor, str(src)
    if src:
        actor, _ = load_checkpoint(src)
        return actor, str(src)
    out = bc.run(bc_config(cfg), ctx)
    return out["actor"], out["checkpoint"]


def set_log_std(actor, value: float) -> None:
    """Make the cloned actor's exploration noise state-independent, log sigma = ``value``.

    Cloning fits tanh(mu) only, so the log-sigma half of the head is whatever its
    initialization gives (sigma ~ 1 in pre-tanh units): sampled actions are then near-random and
    the first collection rounds collide (81 % of the episodes at N = 2) before the critic has
    seen the cloned policy at all.  Zeroing that half's weights and setting its bias starts SAC
    from the cloned policy plus small noise; SAC then learns log sigma as usual."""
    k = actor.act_dim
    with torch.no_grad():
        actor.head.weight[k:].zero_()
        actor.head.bias[k:].fill_(float(value))


def run(cfg, ctx: C.Context) -> dict:
    cfg = train_config(cfg)
    a = cfg.algo
    env = ctx.make_env(1, 0)
    gi = GoalInput(env, "task")
    actor, source = cloned_actor(cfg, ctx)
    if a.init_log_std is not None:
        set_log_std(actor, float(a.init_log_std))
    if actor.obs_dim != env.obs_dim:
        raise ValueError(f"algo.actor_in: actor takes observations of width {actor.obs_dim}, "
                         f"the env gives {env.obs_dim}")
    torch.manual_seed(int(cfg.seed))
    agent = SACAgent(cfg, ctx, gi.dim, actor=actor.train())
    rb = make_her_buffer(cfg, env, gi, her=False)
    seeded = 0
    if a.dataset_in and not (ctx.resume and (Path(ctx.run_dir) / "data" /
                                                    "sac_finetune_replay").exists()):
        data = S.conform(S.load_dataset(a.dataset_in, required=S.OFFPOLICY_KEYS),
                         env.obs_dim, ctx.params.n)
        rb.extend(data)
        seeded = int(data.batch_size[0])
    train = train_stream if a.collect == "stream" else train_online
    hist = train(cfg, ctx, agent, gi, rb, "sac_finetune",
                 warmup_updates=int(a.warmup_updates), dwell_bonus=float(a.dwell_bonus))
    actor = agent.actor.eval()
    ck = Path(ctx.run_dir) / "checkpoints" / "sac_finetune.pt"
    save_checkpoint(actor, ck, {"source": source})
    return {"actor": actor, "source_actor": source, "replay_seeded": seeded, "training": hist,
            "checkpoint": str(ck), "dataset": str(Path(ctx.run_dir) / "data" /
                                                  "sac_finetune_replay")}
