"""Tests of the batched goal-reaching TorchRL env (issue 2)."""

import math

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from hybridrl.envs import HybridArmEnv, UniformGoalSampler, make_env
from hybridrl.envs.goals import NarrowGoalSampler
from hybridrl.plant import collision_potential, collision_report, forward_kinematics, max_reach, presets
from hybridrl.plant.kinematics import joint_limits, touching_angle

torch.set_num_threads(1)


def _step(env, td, a):
    td = td.clone()
    td["action"] = a
    return env.step(td)["next"]


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("mode", ["normalized", "raw"])
def test_check_env_specs(n, mode):
    env = HybridArmEnv(n, batch_size=3, action_mode=mode, seed=0)
    check_env_specs(env, break_when_any_done="both")
    assert env.observation_spec["observation"].shape == (3, 4 * n + 6)
    lo, hi = env.action_spec.space.low[0], env.action_spec.space.high[0]
    if mode == "raw":
        p = env.params
        assert torch.allclose(hi, torch.tensor([p.tau_max, p.mdot_max] * n))
    else:
        assert torch.equal(hi, torch.ones(2 * n)) and torch.equal(lo, -torch.ones(2 * n))


def test_observation_options():
    check_env_specs(HybridArmEnv(2, batch_size=2, seed=0, obs_pressure=True, obs_sincos=True))
    env = HybridArmEnv(2, batch_size=2, seed=0, obs_pressure=True, obs_sincos=True)
    td = env.reset()
    obs, lay = td["observation"], env.obs_layout
    assert obs.shape == (2, 5 * 2 + 6 + 2) == (2, env.obs_dim)
    xs = obs[:, lay["x_slow"]].reshape(2, 2, 5)
    assert torch.allclose(xs[..., 0], torch.zeros(2, 2)) and torch.allclose(xs[..., 1], torch.ones(2, 2))
    assert torch.allclose(xs[..., 3], torch.full((2, 2), env.params.L_rest))
    assert torch.allclose(obs[:, lay["P"]], td["state"][:, 4::6] / env.params.P_max)
    assert torch.equal(obs[:, lay["p_ee"]], td["achieved_goal"])
    assert torch.equal(obs[:, lay["p_goal"]], td["desired_goal"])
    plain = HybridArmEnv(2, batch_size=2, seed=0).reset()["observation"]
    assert plain.shape == (2, 14)
    assert torch.equal(plain[:, 8:], obs[:, 10:16])


def _rollout(env, steps, seed):
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    out = []
    for _ in range(steps):
        a = torch.rand(env.batch_size[0], env.params.nq, generator=g) * 2 - 1
        nxt = _step(env, td, a)
        out.append(nxt)
        td = env.reset(nxt.clone().set("_reset", nxt["done"])) if nxt["done"].any() else nxt
    return torch.stack(out)


def test_seeded_rollouts_reproduce():
    r1 = _rollout(HybridArmEnv(2, batch_size=4, seed=7), 40, 0)
    env = HybridArmEnv(2, batch_size=4, seed=7)
    r2 = _rollout(env, 40, 0)
    assert (r1 == r2).all()
    env.set_seed(7)
    assert (_rollout(env, 40, 0) == r1).all()
    other = HybridArmEnv(2, batch_size=4, seed=8).reset()["desired_goal"]
    assert not torch.equal(other, r1[0]["desired_goal"])
    # the env never touches the global RNG
    torch.manual_seed(3)
    HybridArmEnv(2, batch_size=4, seed=7).reset()
    s = torch.rand(1)
    torch.manual_seed(3)
    assert torch.equal(s, torch.rand(1))


@pytest.mark.parametrize("n", [1, 2, 3])
@pytest.mark.parametrize("mode", ["normalized", "raw"])
def test_holding_action_keeps_home(n, mode):
    env = HybridArmEnv(n, batch_size=2, action_mode=mode, seed=1)
    td = env.reset()
    p = env.params
    q_home = env.q_home
    assert torch.allclose(td["achieved_goal"][0], forward_kinematics(p, q_home))
    assert torch.equal(td["state"][0], env.x_home)
    assert float(env.x_home[4::6].min()) > 0  # home needs positive holding pressure
    a = env.home_action()
    p0 = td["achieved_goal"].clone()
    for _ in range(60):
        td = _step(env, td, a)
        assert not td["done"].any()
    drift = (td["achieved_goal"] - p0).norm(dim=-1).max()
    assert drift < 1e-5, drift  # < 0.01 mm after 0.3 s at the (for N >= 2 unstable) home pose
    a_n = a / env._a_scale
    want = -td["dist"] / max_reach(p) - 0.01 * (a_n**2).sum(-1, keepdim=True)
    assert torch.allclose(td["reward"], want, atol=1e-6)


def test_zero_action_is_not_holding():
    """Sanity check of the action map: a = 0 commands P_max / 2, far above the holding pressure."""
    env = HybridArmEnv(1, batch_size=1, seed=0)
    td = env.reset()
    for _ in range(40):
        td = _step(env, td, torch.zeros(1, 2))
    assert float(td["state"][0, 4]) > 10 * float(env.x_home[4])
    assert float(td["state"][0, 2]) > env.params.L_rest + 1e-3


def test_settle_terminates():
    env = HybridArmEnv(1, batch_size=2, seed=0)
    td = env.reset()
    td["desired_goal"][0] = td["achieved_goal"][0]
    a = env.home_action()
    for k in range(1, env.settle_steps + 1):
        td = _step(env, td, a)
        assert td["in_tol_steps"][0].item() == k and td["in_tol_steps"][1].item() == 0
        done = k == env.settle_steps
        assert td["terminated"][0].item() == done and td["settled"][0].item() == done
        assert not td["done"][1].item() and not td["truncated"].any()
    a_n = a[0]
    want = -td["dist"][0] / env.reach - 0.01 * (a_n**2).sum() + 10.0
    assert torch.allclose(td["reward"][0], want, atol=1e-6)


def test_truncation_after_max_steps():
    env = HybridArmEnv(1, batch_size=2, seed=0, max_steps=5)
    td = env.reset()
    for k in range(1, 6):
        td = _step(env, td, env.home_action())
        assert td["episode_step"].eq(k).all()
    assert td["truncated"].all() and td["done"].all() and not td["terminated"].any()


def test_collision_terminates():
    p = presets(2)
    env = HybridArmEnv(p, batch_size=2, seed=0)
    td = env.reset()
    x = td["state"].clone()
    x[1, 6] = touching_angle(p, 1) + 0.01  # pitch joint beyond the touching angle
    x[0, 6] = touching_angle(p, 1) - 0.05  # inside the 0.15 rad margin: potential, no contact
    td["state"] = x
    td = env.reset(td, set_state=True)
    assert torch.equal(td["state"], x)
    nxt = _step(env, td, env.home_action())
    assert nxt["collision_adjacent"].squeeze(-1).tolist() == [False, True]
    assert nxt["collision"].squeeze(-1).tolist() == [False, True]
    assert nxt["terminated"].squeeze(-1).tolist() == [False, True]
    a = env.home_action()
    q = nxt["state"][:, [0, 2, 6, 8]]
    Phi = collision_potential(p, q, margin=0.15).unsqueeze(-1)
    assert 0 < Phi[0].item() < 1 < Phi[1].item()
    want = (-nxt["dist"] / max_reach(p) - 0.01 * (a**2).sum(-1, keepdim=True)
            - (10 * Phi).clamp_max(20) - 100 * nxt["collision"].float())
    assert torch.allclose(nxt["reward"], want, atol=1e-5)
    # far beyond contact the potential term saturates at -20
    x[1, 6] = touching_angle(p, 1) + 0.3
    td["state"] = x
    nxt = _step(env, env.reset(td, set_state=True), a)
    rest = nxt["reward"][1] + nxt["dist"][1] / max_reach(p) + 0.01 * (a[1]**2).sum()
    assert abs(rest.item() + 120.0) < 1e-4


def test_divergence_is_flagged_and_isolated():
    ref = HybridArmEnv(2, batch_size=3, seed=5)
    env = HybridArmEnv(2, batch_size=3, seed=5)
    td_ref, td = ref.reset(), env.reset()
    a = torch.rand(3, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    td_ref, td = _step(ref, td_ref, a), _step(env, td, a)
    x = td["state"].clone()
    x[1, 3] = float("nan")       # corrupted state in env 1
    x[2, 1] = 1e6                # theta_dot far beyond the bounds in env 2
    td["state"] = x
    nxt, nxt_ref = _step(env, td, a), _step(ref, td_ref, a)
    assert nxt["diverged"].squeeze(-1).tolist() == [False, True, True]
    assert nxt["terminated"].squeeze(-1).tolist() == [False, True, True]
    assert torch.isfinite(nxt["state"]).all() and torch.isfinite(nxt["observation"]).all()
    assert torch.isfinite(nxt["reward"]).all() and (nxt["reward"][1:] <= -100).all()
    assert torch.equal(nxt["state"][1], env.x_home)   # no finite state known: home
    assert torch.equal(nxt["state"][2], x[2])         # last finite state
    for key in ("state", "observation", "reward", "dist", "done"):
        assert torch.equal(nxt[key][0], nxt_ref[key][0]), key
    # the flagged envs restart cleanly through a partial reset
    nxt = env.reset(nxt.set("_reset", nxt["done"]))
    assert torch.equal(nxt["state"][1:], env.x_home.expand(2, -1))
    assert not nxt["diverged"].any()


def test_plant_divergence_in_raw_mode():
    """Raw mass flow pumped into a chamber runs its pressure away: the episode ends diverged."""
    env = HybridArmEnv(1, batch_size=2, action_mode="raw", seed=0,
                       state_bounds={"P_hi": 60e3})
    td = env.reset()
    a = torch.tensor([[0.0, 5e-3], [0.0, 0.0]])
    for _ in range(200):
        td = _step(env, td, a)
        if td["done"].any():
            break
    assert td["diverged"].squeeze(-1).tolist() == [True, False]
    assert float(td["state"][0, 4]) <= 60e3


def test_bad_inputs_raise():
    env = HybridArmEnv(2, batch_size=3, seed=0)
    td = env.reset()
    a = torch.zeros(3, 4)
    a[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite action in envs \[1\]"):
        _step(env, td, a)
    with pytest.raises(ValueError, match="expected"):
        _step(env, td, torch.zeros(3, 5))
    # out of range: clamped by default (documented), raises with strict_actions
    big = torch.full((3, 4), 3.0)
    assert torch.equal(_step(env, td, big)["state"], _step(env, td, torch.ones(3, 4))["state"])
    strict = HybridArmEnv(2, batch_size=3, seed=0, strict_actions=True)
    with pytest.raises(ValueError, match="out of range"):
        _step(strict, strict.reset(), big)
    raw = HybridArmEnv(2, batch_size=3, action_mode="raw", seed=0, strict_actions=True)
    with pytest.raises(ValueError, match="out of range"):
        _step(raw, raw.reset(), torch.tensor([[0.0, 1e-2, 0.0, 0.0]] * 3))
    for n in (0, 6):
        with pytest.raises(ValueError, match="not supported"):
            HybridArmEnv(n)
    with pytest.raises(ValueError, match="action_mode"):
        HybridArmEnv(1, action_mode="flow")
    with pytest.raises(ValueError, match="batch_size"):
        HybridArmEnv(1, batch_size=(2, 3))
    with pytest.raises(ValueError, match="state_bounds"):
        HybridArmEnv(1, state_bounds={"speed": 1.0})
    with pytest.raises(ValueError, match="unknown env"):
        make_env("tracking")
    bad = td.clone()
    bad["state"] = torch.full((3, 12), float("nan"))
    with pytest.raises(ValueError, match="reset state"):
        env.reset(bad, set_state=True)


def test_partial_reset_only_resets_masked_envs():
    env = HybridArmEnv(2, batch_size=4, seed=3)
    td = env.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(10):
        td = _step(env, td, torch.rand(4, 4, generator=g) * 2 - 1)
    before = td.clone()
    mask = torch.tensor([True, False, True, False]).unsqueeze(-1)
    td = env.reset(td.set("_reset", mask))
    for i in (0, 2):
        assert torch.equal(td["state"][i], env.x_home)
        assert td["episode_step"][i].item() == 0 and td["in_tol_steps"][i].item() == 0
        assert not torch.equal(td["desired_goal"][i], before["desired_goal"][i])
    for i in (1, 3):
        for key in ("state", "desired_goal", "goal_q", "episode_step", "observation"):
            assert torch.equal(td[key][i], before[key][i]), key
        assert td["episode_step"][i].item() == 10


def test_rollout_random_policy_batch16():
    env = make_env("goal", params=3, batch_size=16, seed=0)
    torch.manual_seed(0)
    r = env.rollout(40, break_when_any_done=False)
    assert r.batch_size == (16, 40)
    assert torch.isfinite(r["next", "state"]).all() and torch.isfinite(r["next", "reward"]).all()
    assert (r["next", "episode_step"] == r["episode_step"] + 1).all()
    done = r["next", "done"][:, :-1].squeeze(-1)
    after = r["episode_step"][:, 1:].squeeze(-1)
    assert (after[done] == 0).all() and (after[~done] > 0).all()
    assert torch.equal(r["next", "collision"],
                       r["next", "collision_adjacent"] | r["next", "collision_non_adjacent"])
    coll = r["next", "collision"]
    assert coll.any() and (r["next", "reward"][coll] <= -100).all()
    assert torch.equal(r["next", "terminated"], coll | r["next", "settled"] | r["next", "diverged"])
    # HER helpers: the stored reward is recomputed from the transition
    want, settled = r["next", "reward"], r["next", "settled"]
    got = env.relabel_reward(r, settled=settled)
    assert torch.allclose(got, want, atol=1e-5)
    h = r.clone()
    h["desired_goal"] = h["next", "achieved_goal"]  # relabelled to the achieved position
    delta = env.relabel_reward(h, settled=settled) - got
    assert torch.allclose(delta, r["next", "dist"] / env.reach, atol=1e-5)
    obs = env.relabel_observation(r["observation"], h["desired_goal"])
    g = env.obs_layout["p_goal"]
    assert torch.equal(obs[..., g], h["desired_goal"])
    assert torch.equal(obs[..., :g.start], r["observation"][..., :g.start])


@pytest.mark.parametrize("n", [1, 2, 3])
def test_goal_sampler(n):
    p = presets(n)
    s = UniformGoalSampler(p)
    pg, q = s.sample(300, torch.Generator().manual_seed(0))
    assert pg.shape == (300, 3) and q.shape == (300, 2 * n)
    lo, hi = joint_limits(p, margin=0.15)
    th, L = q[:, 0::2], q[:, 1::2]
    assert (th >= torch.tensor(lo)).all() and (th <= torch.tensor(hi)).all()
    assert (L >= p.L_rest).all() and (L <= p.L_max).all()
    adj, non = collision_report(p, q)
    assert not (adj | non).any()
    assert torch.allclose(pg, forward_kinematics(p, q), atol=1e-6)
    assert (pg.norm(dim=-1) <= max_reach(p) + 1e-6).all()
    pg2, _ = s.sample(300, torch.Generator().manual_seed(0))
    assert torch.equal(pg, pg2)
    # yaw uniform over the full circle
    assert th[:, 0].min() < -math.pi + 0.2 and th[:, 0].max() > math.pi - 0.2


def test_registry_and_named_sampler():
    """make_env builds the registered env with the keyword arguments given (the same env as the
    constructor's), and a sampler given by name is built on the env's own arm."""
    env = make_env("goal", params=2, batch_size=3, seed=5)
    ref = HybridArmEnv(2, batch_size=3, seed=5)
    assert type(env) is HybridArmEnv and env.params.n == 2 and env.batch_size == (3,)
    assert torch.equal(env.reset()["desired_goal"], ref.reset()["desired_goal"])
    env = make_env("goal", params=2, batch_size=3, goal_sampler="narrow", seed=5)
    assert isinstance(env.goal_sampler, NarrowGoalSampler) and env.goal_sampler.p.n == 2
    ref = HybridArmEnv(2, batch_size=3, seed=5, goal_sampler=NarrowGoalSampler(presets(2)))
    td, td_ref = env.reset(), ref.reset()
    assert torch.equal(td["desired_goal"], td_ref["desired_goal"])
    assert torch.equal(td["goal_q"], td_ref["goal_q"])
    with pytest.raises(ValueError, match="unknown goal sampler"):
        make_env("goal", params=2, goal_sampler="ring")


def test_float64_matches_float32():
    e32 = HybridArmEnv(2, batch_size=2, seed=4)
    e64 = HybridArmEnv(2, batch_size=2, seed=4, dtype=torch.float64)
    check_env_specs(HybridArmEnv(2, batch_size=2, seed=4, dtype=torch.float64))
    t32, t64 = e32.reset(), e64.reset()
    assert t64["state"].dtype == torch.float64
    assert torch.allclose(t32["desired_goal"].double(), t64["desired_goal"], atol=1e-6)
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        a = torch.rand(2, 4, generator=g, dtype=torch.float64) * 2 - 1
        t32, t64 = _step(e32, t32, a.float()), _step(e64, t64, a)
    assert torch.allclose(t32["achieved_goal"].double(), t64["achieved_goal"], atol=1e-4)


def test_ideal_pressure_model_sets_pressure_to_its_command():
    """RQ6's rigid-plant ablation: P is the command at the end of the step, the valve flow is
    zero and the bellows respond at once; the dynamic model lags behind the same command."""
    p = presets(2)
    envs = {m: HybridArmEnv(p, batch_size=4, seed=0, pressure_model=m) for m in ("dynamic", "ideal")}
    out = {}
    for m, env in envs.items():
        td = env.reset()
        a = torch.zeros(4, 4)
        a[:, 1::2] = torch.tensor([-0.5, 0.2])  # P_cmd = 12.5 and 30 kPa
        td.set("action", a)
        out[m] = env.step(td).get("next")
    P_cmd = torch.tensor([12.5e3, 30e3])
    P_ideal = out["ideal"].get("state")[:, 4::6]
    P_dyn = out["dynamic"].get("state")[:, 4::6]
    assert (out["ideal"].get("u")[:, 1::2] == 0).all()
    torch.testing.assert_close(P_ideal, P_cmd.expand(4, 2))
    assert ((P_dyn - P_cmd).abs() > 2000.0).any()  # lambda_P = 50 1/s: far from it after 5 ms
    L_dot = {m: o.get("state")[:, 3::6] for m, o in out.items()}
    assert (L_dot["ideal"].abs() > L_dot["dynamic"].abs()).all()  # the step input acts at once
    with pytest.raises(ValueError, match="pressure_model='bogus'"):
        HybridArmEnv(p, pressure_model="bogus")
    with pytest.raises(ValueError, match="needs action_mode='normalized'"):
        HybridArmEnv(p, action_mode="raw", pressure_model="ideal")
