"""Shared parts of the learning algorithms: the run context, rollouts into the replay schema,
the supervised fit of the student
(``fitting``), evaluation and export; the atomic run-state files are in ``runfiles``.

Every algorithm is ``run(cfg, ctx) -> dict`` with ``cfg`` the typed config
(``hybridrl.config.TrainConfig``, read as attributes: ``cfg.fit.lr``; a resolved mapping is
checked and typed by ``hybridrl.config.train_config`` on entry) and ``ctx`` a ``Context``.
The defaults are conf/'s YAML files, nowhere else.  Config sections the algorithms read:
``algo`` (the algorithm's own options), ``student`` (network), ``fit`` (supervised fitting),
``budget`` (episodes, epochs, evaluation sizes), ``eval``, ``seed``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tensordict import TensorDict

from ..config import train_config
from ..data import schema as S
from ..envs.goal_env import HybridArmEnv
from ..envs.goals import AdmittedGoalSampler, RegionGoalSampler, goal_features  # noqa: F401
from ..eval.protocol import PolicyAdapter, evaluate
from ..plant.params import ArmParams
from ..policy import StudentActor, config_hash, export, load_checkpoint, save_checkpoint
from ..rollout import episodes
from .fitting import fit_student, hold_weights, new_student, split_by_episode  # noqa: F401
from .runfiles import read_json, torch_save_atomic, write_json  # noqa: F401



# ----------------------------------------------------------------------------------------------
# context
# ----------------------------------------------------------------------------------------------
class _NullBar:
    def __init__(self, *a, **k):
        pass

    def update(self, n=1):
        pass

    def set_postfix(self, *a, **k):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _NullWriter:
    def add_scalar(self, *a, **k):
        pass

    def flush(self):
        pass

    def close(self):
        pass


@dataclass
class Context:
    """What an algorithm gets besides its config.

    run_dir: the run directory (checkpoints, datasets, export).  writer: a TensorBoard
    ``SummaryWriter`` (or anything with ``add_scalar``).  params: the arm's ``ArmParams``.
    make_teacher: ``() -> protocol policy`` (the teacher acting on the env).  factory: picklable
    teacher factory for the labeller pool (``factory()`` has ``label`` and ``canonicalize``).
    labeller: a ``hybridrl.teachers.labeller.Labeller`` over ``factory``.  goal_sampler: the
    task's goal sampler (nominal model).  env_kwargs: extra ``HybridArmEnv`` options (obs
    options).  resume: continue from the run directory's last completed round or epoch.
    progress: ``(desc, total) -> bar`` with ``update(n)``/``close()`` (tqdm in scripts).
    plants: the plants of the training rollouts, ``[(name, ArmParams)]`` (default: the nominal
    ``params`` alone); rollout batch j runs on plant j mod len(plants), while the teacher keeps
    the nominal model (``env.train_plants``: training under mass and payload errors).
    estimator: the teacher's gated estimator (``{"gate_radius": m}``; its gains are the
    ``DisturbanceEstimator`` defaults the teacher uses) when it has integral action, else None; its estimate at each recorded state is then stored as ``d_hat``
    and passed to the labeller (``attach_d_hat``).
    """

    run_dir: Path
    params: ArmParams
    make_teacher: Callable[[], Any] | None = None
    factory: Any = None
    labeller: Any = None
    goal_sampler: Any = None
    writer: Any = field(default_factory=_NullWriter)
    env_kwargs: dict = field(default_factory=dict)
    resume: bool = False
    progress: Callable = _NullBar
    seed: int = 0
    max_steps: int = 500
    plants: list | None = None
    estimator: dict | None = None
    _teacher_local: Any = None

    def plant(self, j: int):
        """(name, ArmParams) of training rollout batch ``j``."""
        plants = self.plants or [("nominal", self.params)]
        return plants[int(j) % len(plants)]

    def make_env(self, batch: int, seed: int, goal_sampler=None, plant=None, **kw) -> HybridArmEnv:
        """A normalized-action env of ``batch`` envs on ``plant`` (an ArmParams; default the
        nominal plant), goals from ``goal_sampler`` (default: the task's)."""
        return HybridArmEnv(plant or self.params, batch_size=batch, seed=int(seed),
                            goal_sampler=goal_sampler or self.goal_sampler,
                            max_steps=self.max_steps, **{**self.env_kwargs, **kw})

    def teacher(self):
        """A local teacher object (``factory()``): ``canonicalize`` and ``label``."""
        if self._teacher_local is None:
            self._teacher_local = self.factory()
        return self._teacher_local

    def log(self, tag: str, value: float, step: int) -> None:
        if value is not None and math.isfinite(float(value)):
            self.writer.add_scalar(tag, float(value), int(step))


# ----------------------------------------------------------------------------------------------
# rollouts into the schema
# ----------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """A batch of episodes flattened into the schema (episode-contiguous, env-major order)."""

    data: TensorDict  # [M] transitions
    outcome: dict  # per-episode numpy arrays: settled, collision, diverged, length, goal_ok
    steps: int  # env steps taken (batch steps x B)


def transition(td: TensorDict, a: torch.Tensor, a_t: torch.Tensor, nxt: TensorDict) -> TensorDict:
    """The schema record [B] of one batched env step: the state the step started from (``td``),
    the executed action ``a``, the label ``a_t`` and the step's outcome ``nxt``."""
    B = a.shape[0]
    return TensorDict({
        S.OBS: td.get("observation"), S.ACTION: a, S.TEACHER_ACTION: a_t,
        S.ACHIEVED: td.get("achieved_goal"), S.DESIRED: td.get("desired_goal"),
        S.GOAL_Q: td.get("goal_q"), S.STATE: td.get("state"),
        S.NEXT: TensorDict({
            S.OBS: nxt.get("observation"), S.ACHIEVED: nxt.get("achieved_goal"),
            S.DESIRED: nxt.get("desired_goal"), S.STATE: nxt.get("state"),
            S.REWARD: nxt.get("reward"), S.DONE: nxt.get("done"),
            S.TERMINATED: nxt.get("terminated"), S.TRUNCATED: nxt.get("truncated"),
            "collision": nxt.get("collision"), "diverged": nxt.get("diverged"),
            "settled": nxt.get("settled")}, batch_size=[B]),
    }, batch_size=[B])


@torch.no_grad()
def rollout(env: HybridArmEnv, policy, episodes_offset: int = 0, round_index: int = 0,
            teacher=None, beta: float = 0.0, rng: torch.Generator | None = None,
            progress=None, max_steps: int | None = None, noise=None) -> Rollout:
    """Roll out the protocol policy ``policy`` (``reset(td)``, ``act(td) -> action [B, 2N]``)
    from a fresh reset of ``env`` until every episode ended; record every transition of every
    live episode.

    teacher: a protocol policy run alongside (reset on the same goals); its action is stored as
    ``teacher_action`` and, with probability ``beta`` per step, executed instead of the
    policy's (DAgger's mixing).  Without a teacher, ``teacher_action`` is the policy's action.
    noise: ``noise(a [B, 2N]) -> executed action`` applied to what would be executed (DART's
    noise injection: the demonstrator's clean action stays the label, ``teacher_action``, and
    ``action`` records what the plant received).
    """
    B = env.batch_size[0]
    labels = {}

    def act(td):  # the executed action; the label (teacher or policy) kept for the record
        a = policy.act(td).to(env.dtype)
        a_t = teacher.act(td).to(env.dtype) if teacher is not None else a
        if teacher is not None and beta > 0:
            use_t = torch.rand(B, generator=rng) < beta
            a = torch.where(use_t.unsqueeze(-1), a_t, a)
        if noise is not None:
            a = noise(a).to(env.dtype)
        labels["a_t"] = a_t
        return a

    def reset(td):
        policy.reset(td)
        if teacher is not None:
            teacher.reset(td)

    steps, total = [], 0
    outcome = {k: np.zeros(B, dtype=bool) for k in ("settled", "collision", "diverged")}
    length = np.zeros(B, dtype=np.int64)
    for st in episodes(env, act, max_steps, reset=reset, progress=progress):
        alive, nxt = st.alive, st.next
        rec = transition(st.td, st.action, labels["a_t"], nxt)
        rec.set("alive", alive.clone())
        steps.append(rec)
        total += int(alive.sum())
        length += alive.numpy()
        for k in outcome:
            outcome[k] |= (alive & nxt.get(k).squeeze(-1)).numpy()
    traj = torch.stack(steps, 1)  # [B, T']
    Tn = traj.shape[1]
    traj.set(S.EPISODE, (episodes_offset + torch.arange(B)).view(B, 1, 1).expand(B, Tn, 1).clone())
    traj.set(S.STEP, torch.arange(Tn).view(1, Tn, 1).expand(B, Tn, 1).clone())
    traj.set(S.ROUND, torch.full((B, Tn, 1), int(round_index), dtype=torch.int64))
    traj.set(S.WEIGHT, torch.ones(B, Tn, 1))
    mask = traj.get("alive")
    flat = traj[mask].exclude("alive")  # env-major, time-ordered within an episode
    goal_ok = np.ones(B, dtype=bool)
    for pol in (policy, teacher):
        if pol is not None and getattr(pol, "goal_ok", None) is not None:
            goal_ok &= np.asarray(pol.goal_ok.cpu().numpy(), dtype=bool)
    outcome["length"] = length
    outcome["goal_ok"] = goal_ok
    # the env's float dtype may be float64: store the schema's float32
    flat = flat.apply(lambda x: x.float() if x.is_floating_point() else x)
    return Rollout(flat, outcome, total)


# ----------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------
def student_policy(actor: StudentActor) -> PolicyAdapter:
    def fn(obs):
        with torch.no_grad():
            return actor(obs.float())
    return PolicyAdapter(fn)


def eval_student(ctx: Context, actor, episodes: int, seed: int, batch: int | None = None,
                 goal_sampler=None) -> dict:
    """The protocol on the task's goals: summary dict (success/collision rates with Wilson
    intervals, mean steps to settle, final distance)."""
    pol = actor if hasattr(actor, "act") else student_policy(actor)
    bar = ctx.progress(f"eval seed {seed}", None)
    r = evaluate(pol, ctx.params, episodes=int(episodes), seed=int(seed),
                 goal_sampler=goal_sampler or ctx.goal_sampler, batch=batch,
                 max_steps=ctx.max_steps, env_kwargs=ctx.env_kwargs, progress=bar.update)
    bar.close()
    return r.summary()


def selection_fn(ctx: Context, cfg, seed: int):
    """Held-out settled success (``fit.select_episodes`` rollouts on a training-side seed)."""
    n = int(train_config(cfg).fit.select_episodes)
    sampler = AdmittedGoalSampler(ctx.goal_sampler, ctx.teacher().canonicalize)

    def fn(actor):
        return eval_student(ctx, actor, n, seed, goal_sampler=sampler)["success"]["rate"]
    return fn


def final_evaluation(ctx: Context, cfg, actor, tag: str = "final") -> dict:
    """Evaluate ``actor`` (and with ``eval.teacher`` the teacher on the same goals) at the
    evaluation seeds of ``budget.eval_seeds`` with ``budget.eval_episodes`` each."""
    cfg = train_config(cfg)
    out, b = {}, cfg.budget
    for s in b.eval_seeds:
        out[f"student_seed{s}"] = eval_student(ctx, actor, int(b.eval_episodes), int(s),
                                               batch=b.eval_batch)
        if cfg.eval.teacher and ctx.make_teacher is not None:
            out[f"teacher_seed{s}"] = eval_student(ctx, ctx.make_teacher(),
                                                   int(b.eval_episodes), int(s),
                                                   batch=b.eval_batch)
    return out


# ----------------------------------------------------------------------------------------------
# export
# ----------------------------------------------------------------------------------------------
def export_metadata(ctx: Context, cfg: dict, extra: dict | None = None) -> dict:
    """The export's metadata; ``cfg``: the run's config as a mapping (``run_dir/config.yaml``,
    whose hash it records)."""
    p = ctx.params
    env = ctx.make_env(1, 0)
    layout = {k: [s.start, s.stop] for k, s in env.obs_layout.items()}
    return {
        "N": p.n, "obs_dim": env.obs_dim, "obs_layout": layout,
        "obs_options": {"obs_pressure": env.obs_pressure, "obs_sincos": env.obs_sincos,
                        "pressure_model": env.pressure_model, "history": env.history,
                        "history_stride": env.history_stride,
                        "history_actions": env.history_actions},
        "encoding": cfg["student"]["encode"],
        "action_map": "tau_i = a[2i] * tau_max; P_cmd_i = (a[2i+1] + 1) / 2 * P_max "
                      "(hybridrl.actions.action_to_commands); inner feedback-linearizing "
                      "pressure loop lambda_P = 50 1/s",
        "limits": {"tau_max": p.tau_max, "P_max": p.P_max, "mdot_max": p.mdot_max},
        "dt": 0.005, "task": cfg["task"]["name"],
        "teacher": cfg["teacher"]["name"], "algo": cfg["algo"]["name"],
        "config_hash": config_hash(cfg), **(extra or {}),
    }


def export_student(ctx: Context, cfg: dict, actor, extra: dict | None = None) -> dict:
    """Write ``run_dir/export/student.{pt,onnx,json}``."""
    return export(actor, Path(ctx.run_dir) / "export" / "student",
                  export_metadata(ctx, cfg, extra))


__all__ = ["AdmittedGoalSampler", "Context", "RegionGoalSampler", "Rollout", "eval_student",
           "export_student", "final_evaluation", "fit_student", "goal_features",
           "hold_weights", "load_checkpoint", "new_student", "read_json",
           "rollout", "save_checkpoint", "selection_fn", "split_by_episode", "transition",
           "torch_save_atomic", "write_json"]
