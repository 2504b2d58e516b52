"""TorchRL environments on the coupled plant, their goal samplers and a plain registry.

    env = make_env("goal", params=3, batch_size=64, seed=0)

``ENVS`` maps a task name to its env class; ``GOAL_SAMPLERS`` (in ``goals``) maps a goal
distribution's name to its sampler class.  With gymnasium installed, importing the package
registers the Gymnasium id ``hybridrl/HybridArm-v0`` (``gym_env``).
"""

from __future__ import annotations

import importlib.util

from .goal_env import HybridArmEnv, default_state_bounds
from .goals import GOAL_SAMPLERS, UniformGoalSampler

ENVS = {"goal": HybridArmEnv}


def make_env(name: str = "goal", **kwargs):
    """Build the env registered under ``name`` in ``ENVS`` with the constructor's keyword args.

    ``goal_sampler`` may be given as a name in ``GOAL_SAMPLERS`` (built on the env's params).
    """
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; allowed: {sorted(ENVS)}")
    sampler = kwargs.get("goal_sampler")
    if isinstance(sampler, str):
        if sampler not in GOAL_SAMPLERS:
            raise ValueError(f"unknown goal sampler {sampler!r}; allowed: {sorted(GOAL_SAMPLERS)}")
        from ..plant.params import presets
        params = kwargs.get("params", 3)
        params = presets(params) if isinstance(params, int) else params
        kwargs["goal_sampler"] = GOAL_SAMPLERS[sampler](params)
    return ENVS[name](**kwargs)


__all__ = ["ENVS", "GOAL_SAMPLERS", "HybridArmEnv", "UniformGoalSampler", "default_state_bounds",
           "make_env"]

if importlib.util.find_spec("gymnasium") is not None:  # optional dependency: the Gymnasium ids
    from . import gym_env as _gym_env
    _gym_env.register_envs()
