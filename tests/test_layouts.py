"""The named layouts (hybridrl.layouts): the state's named indices read the same numbers as
``split_state``, the observation's named blocks hold what the env puts there, and the layouts
refuse a bad N."""

from __future__ import annotations

import pickle

import pytest
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.layouts import ObsLayout, SlowLayout, StateLayout
from hybridrl.plant.dynamics import join_state, split_state
from hybridrl.plant.params import presets


@pytest.mark.parametrize("n", [1, 2, 3])
def test_state_layout_reads_what_split_state_reads(n):
    p = presets(n)
    x = torch.randn(5, p.nx, dtype=torch.float64)
    q, qd, P, z = split_state(p, x)
    lay = StateLayout(n)
    assert lay.width == p.nx
    for name, want in (("q", q), ("qd", qd), ("P", P), ("z", z)):
        assert torch.equal(lay.take(x, name), want), name
        assert torch.equal(x[..., getattr(lay, name)], want), name
    assert torch.equal(x[..., lay.strided("P")], P) and torch.equal(x[..., lay.strided("z")], z)
    assert torch.equal(join_state(p, lay.take(x, "q"), lay.take(x, "qd"), x[..., lay.P],
                                  x[..., lay.z]), x)
    # the slow state [theta, theta_dot, L, L_dot] per segment: its q and qd are x's
    xs = x[..., lay.slow]
    slow = SlowLayout(n)
    assert torch.equal(xs[..., slow.q], q) and torch.equal(xs[..., slow.qd], qd)
    assert torch.equal(lay.segments(x)[..., -1, :], x[..., 6 * (n - 1):])  # one row a segment


def test_layouts_refuse_bad_input():
    with pytest.raises(ValueError, match="n=0"):
        StateLayout(0)
    with pytest.raises(ValueError, match="expected 12"):
        StateLayout(2).take(torch.zeros(3, 10), "q")
    with pytest.raises(AttributeError):
        StateLayout(2).pressure  # noqa: B018  (not a field: P)
    with pytest.raises(ValueError, match="sin/cos"):
        ObsLayout(2, sincos=True).x_slow_q


@pytest.mark.parametrize("kw", [{}, {"obs_pressure": True, "history": 3},
                                {"obs_sincos": True}, {"obs_pressure": True, "history": 2,
                                                       "history_actions": False}])
def test_obs_layout_names_what_the_env_observes(kw):
    env = HybridArmEnv(2, batch_size=4, seed=3, **kw)
    lay = env.obs_layout
    td = env.reset()
    obs = td["observation"]
    assert lay.dim == env.obs_dim == obs.shape[-1]
    assert torch.equal(obs[:, lay.p_goal], td["desired_goal"])
    assert torch.equal(obs[:, lay["p_ee"]], td["achieved_goal"])
    x = td["state"]
    if not env.obs_sincos:  # x_slow's q is the state's q (no sensor noise)
        assert torch.equal(obs[:, lay.x_slow][:, lay.x_slow_q], env.state_layout.take(x, "q"))
    if env.obs_pressure:
        p = env.params
        torch.testing.assert_close(obs[:, lay.P], x[:, env.state_layout.P] / p.P_max)
    # the blocks tile the observation, in order, and the mapping is the export's obs_layout
    stops = [s.stop for s in lay.values()]
    assert [s.start for s in lay.values()] == [0] + stops[:-1] and stops[-1] == lay.dim
    assert pickle.loads(pickle.dumps(lay)) == lay and dict(lay) == dict(lay.items())
