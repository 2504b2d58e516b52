"""Gymnasium interface to the goal-reaching env: the same plant, MDP and seeding, as numpy.

    import gymnasium
    import hybridrl.envs                        # registers the ids below (needs gymnasium)

    env = gymnasium.make("hybridrl/HybridArm-v0", n=2, task="raw")
    obs, info = env.reset(seed=0)               # obs: [D] float32
    obs, r, terminated, truncated, info = env.step(env.action_space.sample())

    venv = gymnasium.make_vec("hybridrl/HybridArm-v0", num_envs=64, n=2)   # one batched plant
    obs, info = venv.reset(seed=0)              # obs: [64, D]

Both classes *wrap* ``HybridArmEnv`` (batch 1, or batch B for the vector env; exposed as
``torchrl_env``): the observation, the action map, the reward, termination and truncation are
that env's, bit for bit (``tests/test_gym_env.py`` compares them).  Only the containers change:
tensors [B, ...] become numpy arrays, the flags Python bools (or [B] arrays).

* ``observation_space``: ``Box(-inf, inf, (D,), float32)``, D = ``torchrl_env.obs_dim`` (4N + 6
  by default; the blocks are ``torchrl_env.obs_layout``).
* ``action_space``: ``Box(lo, hi, (2N,), float32)`` from the env's action spec: [-1, 1]^{2N}
  with ``action_mode="normalized"`` (the MDP's), [+-tau_max, +-mdot_max] (N m, kg/s) with
  ``"raw"``.  Out-of-range actions are clamped (``strict_actions=True``: ValueError).
* ``info``: ``dist`` (m, |p_ee - p_goal| after the step), ``is_success`` (settled: within
  ``tol`` for ``settle_steps`` steps; the +10 bonus was paid and the episode terminated),
  ``collision``, ``diverged`` (the other two ways to terminate, each with the -100 penalty).
* ``reset(seed=s)`` seeds the env's ``torch.Generator`` with s, exactly as
  ``HybridArmEnv(seed=s)``; ``reset()`` without a seed continues it (the first one draws a seed
  from ``np_random``).  Everything is deterministic given the seed.
* ``render_mode``: None only (no renderer; ``scripts/rollout_demo.py`` draws rollouts).
* Precision float32 on ``device`` (default CPU); observations come back to the host as numpy.

Keyword options: ``n`` (segments, 1..5, default 2), ``task`` (goal distribution: a key of
``GOAL_SAMPLERS``: raw (= uniform, the MDP's), narrow, widened; the last two run the IK
canonicalization at every reset, seconds per reset on a CPU), ``render_mode``, and any of
``FORWARDED`` (``HybridArmEnv``'s own options: ``action_mode``, ``max_steps``, ``obs_pressure``,
...), validated by ``HybridArmEnv``.  Bad values raise a one-line ValueError.
"""

from __future__ import annotations

import inspect
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..plant.params import N_MAX, N_MIN, presets
from .goal_env import HybridArmEnv
from .goals import GOAL_SAMPLERS

ENV_ID = "hybridrl/HybridArm-v0"
TASKS = tuple(sorted(GOAL_SAMPLERS))
INFO_KEYS = ("dist", "is_success", "collision", "diverged")

# constructor arguments the wrappers set themselves; the rest of HybridArmEnv's pass through
_SET_HERE = {"params": "use n", "batch_size": "use num_envs of the vector env",
             "goal_sampler": "use task", "seed": "pass reset(seed=...)",
             "dtype": "the spaces are float32"}
FORWARDED = tuple(k for k in inspect.signature(HybridArmEnv.__init__).parameters
                  if k != "self" and k not in _SET_HERE)


def register_envs() -> None:
    """Register ``ENV_ID`` (``gymnasium.make``; ``make_vec`` builds ``HybridArmVectorEnv``).

    Idempotent.  No ``max_episode_steps``: the env truncates itself after ``max_steps``, so a
    ``TimeLimit`` wrapper would only duplicate (or contradict) it.
    """
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(ENV_ID, entry_point=f"{__name__}:HybridArmGymEnv",
                           vector_entry_point=f"{__name__}:HybridArmVectorEnv")


def _build(n, task, render_mode, batch: int, options: dict) -> HybridArmEnv:
    """Validate the wrapper's arguments and build the TorchRL env of ``batch`` envs."""
    if isinstance(n, bool) or not isinstance(n, int) or not N_MIN <= n <= N_MAX:
        raise ValueError(f"n={n!r}; allowed: integers {N_MIN}..{N_MAX} (segments)")
    if task not in GOAL_SAMPLERS:
        raise ValueError(f"task={task!r}; allowed: {', '.join(TASKS)}")
    if render_mode is not None:
        raise ValueError(f"render_mode={render_mode!r}; allowed: None (no renderer)")
    for k in options:
        if k in _SET_HERE:
            raise ValueError(f"option {k}={options[k]!r} is set by the wrapper: {_SET_HERE[k]}")
        if k not in FORWARDED:
            raise ValueError(f"unknown option {k!r}; allowed: n, task, render_mode, "
                             f"{', '.join(FORWARDED)}")
    p = presets(n)
    # seed=0 is a placeholder (reset(seed=...) reseeds): seed=None would draw the env's seed
    # from torch's global RNG, a side effect on the caller's random stream
    return HybridArmEnv(p, batch_size=batch, goal_sampler=GOAL_SAMPLERS[task](p),
                        dtype=torch.float32, seed=0, **options)


def _spaces(env: HybridArmEnv):
    """(observation Box [D], action Box [2N]) of one env of the batch, float32."""
    d = env.observation_spec["observation"].shape[-1]
    obs = spaces.Box(-np.inf, np.inf, shape=(d,), dtype=np.float32)
    a = env.action_spec.space
    act = spaces.Box(a.low[0].cpu().numpy(), a.high[0].cpu().numpy(), dtype=np.float32)
    return obs, act


def _np(t: torch.Tensor) -> np.ndarray:
    """A host copy (returned arrays never alias the env's tensors)."""
    return t.detach().cpu().numpy().copy()


def _seed_of(seed, np_random: np.random.Generator, seeded: bool) -> int | None:
    """The torch seed of a reset: ``seed``, else one drawn from ``np_random`` at the first reset
    (None: keep the generator running)."""
    if seed is not None:
        return int(seed)
    return None if seeded else int(np_random.integers(2**63 - 1))


class HybridArmGymEnv(gymnasium.Env):
    """One goal-reaching episode at a time: ``HybridArmEnv`` with batch size 1 behind numpy.

    ``step(action [2N] float32) -> (obs [D] float32, reward float, terminated, truncated,
    info)``; see the module docstring for the spaces, the info keys and seeding, and
    ``HybridArmEnv`` for the MDP (reward, settle / collision / divergence termination,
    truncation after ``max_steps`` = 500 steps of 5 ms).  After ``terminated`` or ``truncated``
    call ``reset()``.
    """

    metadata = {"render_modes": []}

    def __init__(self, n: int = 2, task: str = "raw", render_mode: str | None = None,
                 **options: Any):
        self.torchrl_env = _build(n, task, render_mode, 1, options)
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self.torchrl_env)
        self._td = None  # the env's tensordict [1] between calls (state, goal, counters)
        self._seeded = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """-> (obs [D] float32, info); ``options`` takes no keys (None or {})."""
        if options:
            raise ValueError(f"reset options {sorted(options)} are not supported; allowed: none")
        super().reset(seed=seed)
        s = _seed_of(seed, self.np_random, self._seeded)
        if s is not None:
            self.torchrl_env.set_seed(s)
            self._seeded = True
        self._td = self.torchrl_env.reset()
        return _np(self._td["observation"][0]), self._info(self._td)

    def step(self, action):
        """action: [2N] (float32; others are cast) -> (obs [D], reward, terminated, truncated,
        info)."""
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        a = torch.as_tensor(np.asarray(action), dtype=torch.float32, device=self.torchrl_env.device)
        if tuple(a.shape) != self.action_space.shape:
            raise ValueError(f"action has shape {tuple(a.shape)}, expected "
                             f"{self.action_space.shape} = [2N]")
        self._td.set("action", a.unsqueeze(0))
        nxt = self.torchrl_env.step(self._td)["next"]
        self._td = nxt
        return (_np(nxt["observation"][0]), float(nxt["reward"]),
                bool(nxt["terminated"]), bool(nxt["truncated"]), self._info(nxt))

    @staticmethod
    def _info(td) -> dict:
        return {"dist": float(td["dist"]), "is_success": bool(td["settled"]),
                "collision": bool(td["collision"]), "diverged": bool(td["diverged"])}


class HybridArmVectorEnv(VectorEnv):
    """B goal-reaching episodes stepped at once on one batched plant (``HybridArmEnv`` [B]).

    Not B copies in a ``SyncVectorEnv``: every ``step`` is one call of the batched plant, as
    in the TorchRL training loops.  ``step(actions [B, 2N]) -> (obs [B, D] float32, rewards [B]
    float64, terminated [B], truncated [B], info)`` with info ``{key: [B], "_key": [B] mask}``
    (Gymnasium's vector convention) for the keys of ``HybridArmGymEnv``.

    ``autoreset_mode`` (Gymnasium's ``AutoresetMode`` or its value):

    * ``"NextStep"`` (default): a lane that ended is reset by the next ``step``, which ignores
      its action and returns its first observation with reward 0 and both flags False;
    * ``"SameStep"``: it is reset in the step that ended it (``step_and_maybe_reset``); the
      returned obs is the new episode's, ``info["final_obs"]`` ([B] object array, None
      elsewhere) and ``info["final_info"]`` hold the ending step's, ``info`` itself is the
      ending transition's;
    * ``"Disabled"``: never; ``reset(options={"reset_mask": mask [B] bool})`` resets lanes.

    Seeding: the lanes share the env's one ``torch.Generator`` (goals of all lanes come from one
    draw), so ``reset(seed=s)`` takes one int; lane i then equals env i of ``HybridArmEnv(...,
    batch_size=B, seed=s)``, not a single env seeded alone.
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 8, n: int = 2, task: str = "raw",
                 render_mode: str | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, **options: Any):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r}; allowed: integers >= 1")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode={autoreset_mode!r}; allowed: "
                             f"{', '.join(m.value for m in AutoresetMode)}") from None
        self.torchrl_env = _build(n, task, render_mode, num_envs, options)
        self.num_envs = num_envs
        self.render_mode = render_mode
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.single_observation_space, self.single_action_space = _spaces(self.torchrl_env)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._td = None
        self._seeded = False
        self._autoreset = np.zeros(num_envs, dtype=bool)  # NextStep: lanes the next step resets

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """-> (obs [B, D] float32, info).  ``seed``: one int (or None); ``options``:
        ``{"reset_mask": [B] bool}`` resets only those lanes (the others keep their state)."""
        if isinstance(seed, (list, tuple, np.ndarray)):
            raise ValueError(f"seed={seed!r}; allowed: one int or None (the lanes share one "
                             "generator)")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if options:
            raise ValueError(f"reset options {sorted(options)} are not supported; allowed: "
                             "reset_mask")
        super().reset(seed=seed)
        s = _seed_of(seed, self.np_random, self._seeded)
        if s is not None:
            self.torchrl_env.set_seed(s)
            self._seeded = True
        if mask is None or self._td is None:
            if mask is not None:
                raise ValueError("reset(options={'reset_mask': ...}) needs a full reset() first")
            self._td = self.torchrl_env.reset()
            self._autoreset[:] = False
        else:
            m = np.asarray(mask)
            if m.shape != (self.num_envs,) or m.dtype != np.bool_:
                raise ValueError(f"reset_mask has shape {m.shape} and dtype {m.dtype}; allowed: "
                                 f"bool [{self.num_envs}]")
            self._td = self._reset_lanes(self._td, m)
            self._autoreset[m] = False
        return _np(self._td["observation"]), self._info(self._td)

    def step(self, actions):
        """actions: [B, 2N] -> (obs [B, D], rewards [B], terminated [B], truncated [B], info)."""
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        env = self.torchrl_env
        a = torch.as_tensor(np.asarray(actions), dtype=torch.float32, device=env.device)
        if tuple(a.shape) != self.action_space.shape:
            raise ValueError(f"actions have shape {tuple(a.shape)}, expected "
                             f"{self.action_space.shape} = [B, 2N]")
        self._td.set("action", a)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            out, self._td = env.step_and_maybe_reset(self._td)
            nxt = out["next"]
        else:
            nxt = env.step(self._td)["next"]
            self._td = nxt
        rew = _np(nxt["reward"].squeeze(-1)).astype(np.float64)
        term = _np(nxt["terminated"].squeeze(-1))
        trunc = _np(nxt["truncated"].squeeze(-1))
        info = self._info(nxt)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            obs = _np(self._td["observation"])
            ended = term | trunc
            if ended.any():
                final = np.full(self.num_envs, None, dtype=object)
                final_obs = _np(nxt["observation"])
                for i in ended.nonzero()[0]:
                    final[i] = final_obs[i]
                info["final_obs"], info["_final_obs"] = final, ended.copy()
                info["final_info"] = self._info(nxt, ended)
                info["_final_info"] = ended.copy()
            return obs, rew, term, trunc, info
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset.any():
            # the lanes that ended at the previous step: their action was applied to the final
            # state in the batched step above (lanes cannot be skipped), now discarded by the reset
            m = self._autoreset.copy()
            self._td = self._reset_lanes(self._td, m)
            rew[m], term[m], trunc[m] = 0.0, False, False
            fresh = self._info(self._td)
            for k in INFO_KEYS:
                info[k][m] = fresh[k][m]
        self._autoreset = term | trunc
        return _np(self._td["observation"]), rew, term, trunc, info

    def _reset_lanes(self, td, mask: np.ndarray):
        """Reset the lanes of ``mask`` [B] in ``td`` (home, fresh goals, counters 0); the
        others keep their values (TorchRL's ``_reset`` merge)."""
        if mask.all():
            return self.torchrl_env.reset()
        td = td.clone()
        td.set("_reset", torch.as_tensor(mask, device=self.torchrl_env.device).unsqueeze(-1))
        return self.torchrl_env.reset(td)

    def _info(self, td, mask: np.ndarray | None = None) -> dict:
        m = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        out = {"dist": _np(td["dist"].squeeze(-1)).astype(np.float64),
               "is_success": _np(td["settled"].squeeze(-1)),
               "collision": _np(td["collision"].squeeze(-1)),
               "diverged": _np(td["diverged"].squeeze(-1))}
        for k in INFO_KEYS:
            out["_" + k] = m.copy()
        return out
