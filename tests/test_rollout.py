"""The rollout engine (hybridrl.rollout.episodes): it stops once every episode is done, its
alive mask is the episodes running before each step, and a TorchRL policy module drives it
exactly as the same network behind a plain callable does."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule

from hybridrl.envs import HybridArmEnv
from hybridrl.policy import StudentActor
from hybridrl.rollout import episodes


def _env():
    return HybridArmEnv(2, batch_size=3, seed=5, max_steps=40)


def test_alive_is_the_mask_before_each_step_and_the_loop_ends_when_all_are_done():
    env = _env()
    steps = list(episodes(env, lambda td: torch.zeros(3, 4)))
    alive = torch.stack([s.alive for s in steps])
    done = torch.stack([s.next["done"].squeeze(-1) for s in steps])
    assert alive[0].all() and len(steps) <= 40
    # an episode is alive at step t iff it was not done at any earlier step
    before = torch.cat([torch.zeros(1, 3, dtype=torch.bool), done[:-1].cumsum(0) > 0])
    assert torch.equal(alive, ~before)
    assert (done.cumsum(0)[-1] > 0).all()  # every episode ended by the last step
    assert [s.t for s in steps] == list(range(len(steps)))


def test_a_tensordict_module_policy_acts_as_its_network():
    torch.manual_seed(0)
    env = _env()
    actor = StudentActor(env.obs_dim, 2, [16]).eval()
    module = TensorDictModule(actor, in_keys=["observation"], out_keys=["action"])
    a = [s.action for s in episodes(env, module)]
    b = [s.action for s in episodes(_env(), lambda td: actor(td.get("observation")))]
    assert len(a) == len(b) and all(torch.equal(x, y) for x, y in zip(a, b))
