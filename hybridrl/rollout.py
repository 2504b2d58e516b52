"""The rollout engine: one loop that steps a batch of goal-reaching episodes from a fresh reset
until every episode has ended (or ``max_steps``), shared by the schema rollouts of the training
algorithms (``algos.common.rollout``: demonstrations, DAgger rounds, SAC's episode loop), the
evaluation protocol (``eval.protocol.evaluate``) and the figures' trajectories.

    for step in episodes(env, act, max_steps, reset=policy.reset):
        step.t, step.td, step.action, step.next, step.alive   # what the consumer records

``act(td) -> action [B, 2N]`` computes the batch's action from the env's tensordict ``td`` (a
protocol policy's ``act``, possibly mixed with a teacher's or with noise by the caller), or
``act`` is a TorchRL policy module (a ``TensorDictModule``, ``ProbabilisticActor``: whatever
writes ``action`` into the tensordict it is given; it sees a shallow copy); the
engine casts it to the env's dtype, steps the env and yields a :class:`Step`.  ``alive`` [B] is
the mask of the episodes still running *before* this step (an episode's last transition is the
step whose ``next["done"]`` is set; the env keeps stepping ended episodes in lock-step, their
transitions are not the episode's).  The loop ends after the step at which every episode is
done.

Why not TorchRL's ``EnvBase.rollout(break_when_all_done=True)``: it stops stepping the ended
envs (partial steps), which changes the draws of the env's shared noise generator (sensor noise
and the per-batch random streams) and so every recorded result; the project's figures were
made with lock-step batches.  The SAC stream (``algos.sac_her.train_stream``) is the other
kind of loop, auto-resetting envs that never stop (TorchRL's ``break_when_any_done=False``
semantics), and keeps its own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase


@dataclass
class Step:
    """One batched env step: ``td`` the tensordict it started from (with ``action`` set),
    ``action`` [B, 2N] in the env's dtype, ``next`` the step's outcome (``env.step(td)["next"]``),
    ``alive`` [B] bool: the episodes running before the step (do not modify), ``t`` its index."""

    t: int
    td: TensorDictBase
    action: torch.Tensor
    next: TensorDictBase
    alive: torch.Tensor


@torch.no_grad()
def episodes(env, act: Callable, max_steps: int | None = None, reset: Callable | None = None,
             progress: Callable | None = None) -> Iterator[Step]:
    """Step ``env`` from ``env.reset()`` with ``act`` until every episode is done (module
    docstring).  reset: ``reset(td)`` called on the reset tensordict first (a policy's
    ``reset``: goal canonicalization, a carry); progress: ``progress(1)`` after each step.
    max_steps: default the env's."""
    if isinstance(act, TensorDictModuleBase):  # a TorchRL policy: its "action" entry
        module = act

        def act(td):
            return module(td.copy()).get("action")
    td = env.reset()
    if reset is not None:
        reset(td)
    B = env.batch_size[0]
    alive = torch.ones(B, dtype=torch.bool)
    for t in range(int(max_steps or env.max_steps)):
        a = act(td).to(env.dtype)
        td.set("action", a)
        nxt = env.step(td).get("next")
        yield Step(t, td, a, nxt, alive)
        alive = alive & ~nxt.get("done").squeeze(-1)
        if progress is not None:
            progress(1)
        if not alive.any():
            break
        td = nxt
