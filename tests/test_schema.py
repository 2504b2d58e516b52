"""The replay schema: keys, validation naming missing keys, conforming foreign datasets,
atomic save/load, TorchRL buffers (tensor, memmap, HER) over schema tensordicts."""

from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

from hybridrl.data import schema as S

torch.set_num_threads(1)


def _data(M=20, D=14, N=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    td = S.empty(D, N, M)
    for k in S.ALL_KEYS:
        v = td.get(k)
        if v.is_floating_point():
            td.set(k, torch.randn(v.shape, generator=g))
    td.set(S.EPISODE, (torch.arange(M) // 5).unsqueeze(-1))
    td.set(S.STEP, (torch.arange(M) % 5).unsqueeze(-1))
    td.set(("next", S.DONE), (torch.arange(M) % 5 == 4).unsqueeze(-1))
    return td


def test_empty_has_every_key_with_schema_shapes():
    td = S.empty(14, 2, 3)
    S.validate(td, N=2)
    assert td["observation"].shape == (3, 14) and td["state"].shape == (3, 12)
    assert td["next", "done"].dtype == torch.bool and td["episode"].dtype == torch.int64
    assert len(S.ALL_KEYS) == len(S.ROOT_KEYS) + len(S.NEXT_KEYS)


def test_validate_names_missing_and_malformed_keys():
    td = _data()
    with pytest.raises(KeyError, match="teacher_action") as e:
        S.validate(td.exclude("teacher_action", ("next", "reward")))
    assert "next/reward" in str(e.value)
    bad = td.clone()
    bad.set("episode", bad["episode"].float())
    with pytest.raises(ValueError, match="'episode' has dtype"):
        S.validate(bad)
    with pytest.raises(ValueError, match="'action' has width 4, schema: 6"):
        S.validate(td, N=3)
    S.validate(td.select(*S.SUPERVISED_KEYS), S.SUPERVISED_KEYS)


def test_conform_fills_defaults_and_drops_extras():
    td = _data().select("observation", "action", "episode", "round")
    td.set("extra", torch.zeros(20, 2))
    out = S.conform(td, 14, 2)
    S.validate(out, N=2)
    assert "extra" not in out.keys()
    assert torch.equal(out["teacher_action"], td["action"])  # label defaults to the action
    assert (out["sample_weight"] == 1).all()


def test_save_load_roundtrip_is_atomic(tmp_path):
    td = _data()
    path = tmp_path / "ds"
    S.save_dataset(td, path)
    back = S.load_dataset(path)
    assert (back == td).all()
    td2 = _data(M=7, seed=1)
    S.save_dataset(td2, path)  # replaces the old dataset in one rename
    assert S.load_dataset(path).batch_size == (7,)
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no temp dirs left
    # a crash while writing leaves only a hidden temp dir; the dataset is untouched

    class Boom(Exception):
        pass

    def fail(tmp):
        os.makedirs(tmp)
        raise Boom

    with pytest.raises(Boom):
        S.atomic_write(path, fail)
    assert S.load_dataset(path).batch_size == (7,)
    with pytest.raises(FileNotFoundError):
        S.load_dataset(tmp_path / "nothing")


@pytest.mark.parametrize("storage", ["lazy_tensor", "lazy_memmap"])
def test_buffers_store_schema_transitions(tmp_path, storage):
    rb = S.make_buffer(50, storage=storage, path=tmp_path / "mm", batch_size=8)
    td = _data()
    rb.extend(td)
    assert len(rb) == 20
    b = rb.sample()
    S.validate(b, N=2)
    S.save_buffer(rb, tmp_path / "saved")
    assert (S.load_dataset(tmp_path / "saved") == td.exclude("index")).all()
    with pytest.raises(ValueError, match="storage"):
        S.make_buffer(5, storage="disk")


def test_her_buffer_on_schema_keys():
    td = _data()

    def reward_fn(x):
        return -(x["next", "achieved_goal"] - x["desired_goal"]).norm(dim=-1, keepdim=True)

    rb = S.make_buffer(100, her={"reward_fn": reward_fn, "her_ratio": 1.0, "strategy": "final",
                                 "achieved_goal_key": ("next", "achieved_goal")})
    rb.extend(td)
    b = rb.sample(10)
    ends = {int(e): td[(td["episode"].squeeze(-1) == e)][-1]["next", "achieved_goal"]
            for e in td["episode"].unique()}
    for i in range(10):
        assert torch.allclose(b["desired_goal"][i], ends[int(b["episode"][i])])
    torch.testing.assert_close(b["next", "reward"], reward_fn(b))


def test_cat_concatenates_in_order():
    a, b = _data(M=5), _data(M=3, seed=2)
    c = S.cat([a, None, b])
    assert c.batch_size == (8,)
    assert torch.equal(c["observation"][5:], b["observation"])
    assert isinstance(c, TensorDict)


def test_her_buffer_samples_after_wrapping_with_extends_of_different_sizes():
    """TorchRL 0.15's HERReplayBuffer raised once its storage wrapped and two extends differed
    in size (its cache key compares cursor tensors); make_buffer's HER buffer keeps sampling."""
    import torch
    from tensordict import TensorDict

    from hybridrl.data import schema as S

    def episodes(n, L):
        d = torch.zeros(n * L, 1, dtype=torch.bool)
        d[L - 1::L] = True
        return TensorDict({"desired_goal": torch.randn(n * L, 3),
                           "achieved_goal": torch.randn(n * L, 3),
                           "next": {"achieved_goal": torch.randn(n * L, 3),
                                    "reward": torch.zeros(n * L, 1), "done": d,
                                    "terminated": d.clone()}}, [n * L])

    rb = S.make_buffer(1000, her=dict(reward_fn=lambda td: torch.zeros(td.shape[0], 1),
                                      achieved_goal_key=("next", "achieved_goal")))
    for k in range(30):  # 30 extends of 20-60 transitions: wraps the 1000 slots
        rb.extend(episodes(1 + k % 3, 20))
        assert rb.sample(64).batch_size[0] == 64
    assert len(rb) == 1000
