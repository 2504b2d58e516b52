"""The Gymnasium interface (issue 24 item 3): registration, the API checker, and equality with the
TorchRL env it wraps (same seed, same actions -> the same numbers)."""

import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from hybridrl.envs import HybridArmEnv, make_env
from hybridrl.envs.gym_env import ENV_ID, HybridArmGymEnv, HybridArmVectorEnv
from hybridrl.envs.goals import WidenedGoalSampler

torch.set_num_threads(1)

# the checker's warnings that this env earns by design: its observation is unbounded, and the
# second check runs on gymnasium.make's wrapped env on purpose
EXPECTED_WARNINGS = ("is -infinity", "is infinity", "different from the unwrapped")


def _check_clean(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=False)
    other = [str(w.message) for w in caught
             if not any(s in str(w.message) for s in EXPECTED_WARNINGS)]
    assert not other, other


def test_registered_env_passes_the_gymnasium_checker():
    spec = gymnasium.spec(ENV_ID)
    assert spec.entry_point == "hybridrl.envs.gym_env:HybridArmGymEnv"
    assert spec.vector_entry_point == "hybridrl.envs.gym_env:HybridArmVectorEnv"
    env = gymnasium.make(ENV_ID, n=2, task="raw")
    assert isinstance(env.unwrapped, HybridArmGymEnv)
    assert env.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (14,), np.float32)
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (4,), np.float32)
    _check_clean(env.unwrapped)
    _check_clean(env)


def _actions(n_steps, dim, seed, scale=1.2):
    # a little beyond the box: both sides must clamp the same way
    return np.random.default_rng(seed).uniform(-scale, scale, (n_steps, dim)).astype(np.float32)


@pytest.mark.parametrize("n, mode", [(2, "normalized"), (1, "raw")])
def test_same_seed_and_actions_give_the_torchrl_env_numbers(n, mode):
    """Observation, reward, flags and info after the same seed and actions are the TorchRL env's,
    exactly, through a truncation and the next (unseeded) reset."""
    gym_env = gymnasium.make(ENV_ID, n=n, task="raw", action_mode=mode, max_steps=6)
    ref = make_env("goal", params=n, batch_size=1, seed=7, action_mode=mode, max_steps=6,
                   goal_sampler="raw")
    hi = ref.action_spec.space.high[0].numpy()
    np.testing.assert_array_equal(gym_env.action_space.high, hi)
    acts = _actions(9, 2 * n, seed=n) * hi
    obs, info = gym_env.reset(seed=7)
    td = ref.reset()
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    assert info["dist"] == float(td["dist"])
    for k, a in enumerate(acts):
        if k == 6:  # truncated after max_steps = 6: both start a new episode, unseeded
            obs, _ = gym_env.reset()
            td = ref.reset()
            np.testing.assert_array_equal(obs, td["observation"][0].numpy())
        obs, r, term, trunc, info = gym_env.step(a)
        td["action"] = torch.from_numpy(a).unsqueeze(0)
        td = ref.step(td)["next"]
        np.testing.assert_array_equal(obs, td["observation"][0].numpy())
        assert r == float(td["reward"]) and info["dist"] == float(td["dist"])
        assert (term, trunc) == (bool(td["terminated"]), bool(td["truncated"]))
        assert trunc == (k == 5)
    # another seed, another goal: the seed reaches the env's generator
    obs8, _ = gym_env.reset(seed=8)
    obs7, _ = gym_env.reset(seed=7)
    assert not np.array_equal(obs7, obs8)
    ref8 = HybridArmEnv(n, seed=8, action_mode=mode).reset()["observation"][0]
    np.testing.assert_array_equal(obs8, ref8.numpy())


def _ref_batch(B, seed, max_steps):
    env = HybridArmEnv(2, batch_size=B, seed=seed, max_steps=max_steps)
    return env, env.reset()


def test_vector_env_same_step_equals_the_torchrl_batch_with_partial_resets():
    """B lanes in one batched plant = HybridArmEnv [B] driven by step_and_maybe_reset, with a
    reset_mask partial reset that staggers the lanes and truncations past it."""
    B = 3
    venv = gymnasium.make_vec(ENV_ID, num_envs=B, n=2, max_steps=4, autoreset_mode="SameStep")
    assert isinstance(venv.unwrapped, HybridArmVectorEnv)
    assert venv.observation_space.shape == (B, 14) and venv.action_space.shape == (B, 4)
    ref, td = _ref_batch(B, 3, 4)
    obs, _ = venv.reset(seed=3)
    np.testing.assert_array_equal(obs, td["observation"].numpy())
    acts = _actions(7, B * 4, seed=0).reshape(7, B, 4)
    mask = np.array([True, False, False])
    ends = {}
    for k, a in enumerate(acts):
        if k == 2:
            obs, _ = venv.reset(options={"reset_mask": mask})
            td["_reset"] = torch.from_numpy(mask).unsqueeze(-1)
            td = ref.reset(td)
            np.testing.assert_array_equal(obs, td["observation"].numpy())
        obs, r, term, trunc, info = venv.step(a)
        td["action"] = torch.from_numpy(a)
        out, td = ref.step_and_maybe_reset(td)
        nxt = out["next"]
        np.testing.assert_array_equal(obs, td["observation"].numpy())
        np.testing.assert_array_equal(r, nxt["reward"].squeeze(-1).numpy())
        np.testing.assert_array_equal(trunc, nxt["truncated"].squeeze(-1).numpy())
        np.testing.assert_array_equal(term, nxt["terminated"].squeeze(-1).numpy())
        ended = term | trunc
        if ended.any():
            ends[k] = ended.tolist()
            for i in ended.nonzero()[0]:
                np.testing.assert_array_equal(info["final_obs"][i], nxt["observation"][i].numpy())
            assert all(info["final_obs"][i] is None for i in (~ended).nonzero()[0])
    # lanes 1, 2 truncated at their 4th step (k = 3), lane 0 four steps after its restart (k = 5)
    assert ends == {3: [False, True, True], 5: [True, False, False]}


def test_vector_env_next_step_autoreset():
    """NextStep: the step after a lane ends returns its new episode (reward 0, flags False) and
    ignores its action; the lanes still running step as in the TorchRL batch."""
    B = 3
    venv = gymnasium.make_vec(ENV_ID, num_envs=B, n=2, max_steps=4)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    ref, td = _ref_batch(B, 5, 4)
    venv.reset(seed=5)
    acts = _actions(5, B * 4, seed=1).reshape(5, B, 4)
    mask = np.array([True, False, False])
    for k in range(4):
        if k == 2:  # lane 0 restarts: lanes 1, 2 end at the 4th step, lane 0 runs on
            venv.reset(options={"reset_mask": mask})
            td["_reset"] = torch.from_numpy(mask).unsqueeze(-1)
            td = ref.reset(td)
        obs, r, term, trunc, _ = venv.step(acts[k])
        td["action"] = torch.from_numpy(acts[k])
        out, td = ref.step_and_maybe_reset(td)
        np.testing.assert_array_equal(obs, out["next", "observation"].numpy())
        np.testing.assert_array_equal(r, out["next", "reward"].squeeze(-1).numpy())
    np.testing.assert_array_equal(trunc, [False, True, True])
    obs, r, term, trunc, info = venv.step(acts[4])
    td["action"] = torch.from_numpy(acts[4])
    out, _ = ref.step_and_maybe_reset(td)
    # lanes 1, 2: their first observation (the reset TorchRL made after the 4th step)
    np.testing.assert_array_equal(obs[1:], td["observation"][1:].numpy())
    np.testing.assert_array_equal(r[1:], [0.0, 0.0])
    assert not (term[1:] | trunc[1:]).any()
    np.testing.assert_array_equal(info["dist"][1:], td["dist"][1:, 0].numpy())
    # lane 0 stepped
    np.testing.assert_array_equal(obs[0], out["next", "observation"][0].numpy())
    assert r[0] == float(out["next", "reward"][0])


def test_task_option_builds_the_task_sampler():
    env = HybridArmGymEnv(n=3, task="widened")
    assert isinstance(env.torchrl_env.goal_sampler, WidenedGoalSampler)
    assert env.observation_space.shape == (18,) and env.action_space.shape == (6,)


@pytest.mark.parametrize("kwargs, words", [
    ({"n": 0}, ["n=0", "1..5"]),
    ({"n": True}, ["n=True", "1..5"]),
    ({"task": "hard"}, ["task='hard'", "narrow", "raw", "widened"]),
    ({"render_mode": "human"}, ["render_mode='human'", "None"]),
    ({"action_mode": "torque"}, ["action_mode='torque'", "normalized", "raw"]),
    ({"max_steps": 0}, ["max_steps=0"]),
    ({"frobnicate": 1}, ["'frobnicate'", "obs_pressure"]),
    ({"seed": 3}, ["seed=3", "reset(seed"]),
    ({"batch_size": 4}, ["batch_size=4", "num_envs"]),
])
@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")  # make's own notice
def test_bad_arguments_are_refused_in_one_line(kwargs, words):
    with pytest.raises(ValueError) as err:
        gymnasium.make(ENV_ID, **kwargs)
    msg = str(err.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_bad_vector_and_reset_arguments_are_refused_in_one_line():
    for kwargs, word in (({"num_envs": 0}, "num_envs=0"),
                         ({"num_envs": 2, "autoreset_mode": "sometimes"}, "'sometimes'")):
        with pytest.raises(ValueError, match=word):
            HybridArmVectorEnv(**kwargs)
    venv = HybridArmVectorEnv(num_envs=2)
    for call, word in ((lambda: venv.reset(seed=[1, 2]), r"seed=\[1, 2\]"),
                       (lambda: venv.reset(options={"reset_mask": np.ones(2, bool)}),
                        "full reset"),
                       (lambda: venv.reset(options={"warm": 1}), "'warm'")):
        with pytest.raises(ValueError, match=word):
            call()
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"reset_mask has shape \(3,\)"):
        venv.reset(options={"reset_mask": np.ones(3, bool)})
    with pytest.raises(ValueError, match=r"shape \(4,\), expected \(2, 4\)"):
        venv.step(np.zeros(4, np.float32))
    env = HybridArmGymEnv(n=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(3,\), expected \(2,\)"):
        env.step(np.zeros(3, np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0.0], np.float32))
