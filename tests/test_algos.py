"""Every algorithm through scripts/train.py's pipeline with tiny budgets, the schema carried from
one algorithm to the next (BC demos -> DAgger -> TD3+BC and SAC fine-tuning), DAgger's label
accounting, and the goal-sampler wrappers.

The teacher here is an in-test stand-in with the goal_teacher interface (a PD law with gravity
and elastic feedforward toward the canonical posture; it "fails" a solve where a command
saturates), so that failed solves occur and the test does not depend on the MPC's speed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scriptload import load_script

ROOT = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)


def _load_train():
    return load_script("scripts/train.py", "train_script")


train = _load_train()


# ---------------------------------------------------------------------------------------------
# stand-in teacher (same interface as hybridrl.teachers.goal_teacher)
# ---------------------------------------------------------------------------------------------
def _pd_action(p, x, q_goal):
    from hybridrl.actions import commands_to_action
    from hybridrl.plant.dynamics import split_state
    from hybridrl.plant.linearize import holding_inputs

    q, qd, _, _ = split_state(p, x)
    tau0, P0 = holding_inputs(p, q_goal)
    tau = tau0 + 4.0 * (q_goal[:, 0::2] - q[:, 0::2]) - 0.3 * qd[:, 0::2]
    Pc = P0 + 2e6 * (q_goal[:, 1::2] - q[:, 1::2]) - 2e4 * qd[:, 1::2]
    return commands_to_action(p, tau, Pc, clip=False)


class StandInLabeller:
    def __init__(self, params_dict):
        from hybridrl.plant.params import ArmParams

        self.p = ArmParams.from_dict(params_dict)

    def canonicalize(self, p_goal):
        from hybridrl.teachers.ik import canonicalize_first

        c = canonicalize_first(self.p, torch.as_tensor(np.asarray(p_goal), dtype=torch.float64))
        return c.q.numpy(), c.ok.numpy()

    def label(self, x, q_goal):
        a = _pd_action(self.p, torch.as_tensor(x, dtype=torch.float64),
                       torch.as_tensor(q_goal, dtype=torch.float64))
        ok = (a.abs() <= 1).all(-1)  # a saturated command counts as a failed solve
        return a.clamp(-1, 1).numpy(), ok.numpy()


    def label_with_jacobian(self, x, q_goal, d_hat=None):
        """The stand-in's label and its Jacobian with respect to x_slow (autograd)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        qg = torch.as_tensor(q_goal, dtype=torch.float64)
        a, ok = self.label(x.numpy(), qg.numpy())
        f = lambda xx, gg: _pd_action(self.p, xx[None], gg[None])[0]  # noqa: E731
        J = torch.func.vmap(torch.func.jacrev(f))(x, qg)  # [M, 2N, 6N]
        n = self.p.n
        cols = [6 * i + c for i in range(n) for c in range(4)]
        J = J[..., cols] * torch.as_tensor(ok, dtype=torch.float64)[:, None, None]
        return a, J.numpy(), ok


class StandInFactory:
    def __init__(self, params_dict, teacher_cfg=None):
        self.params_dict = dict(params_dict)

    def __call__(self):
        return StandInLabeller(self.params_dict)


class StandInPolicy:
    action_mode = "normalized"

    def __init__(self, params):
        self.p = params
        self.lab = StandInLabeller(params.to_dict())

    def reset(self, td):
        q, ok = self.lab.canonicalize(td.get("desired_goal").double().numpy())
        self.q_goal = torch.as_tensor(q)
        self.goal_ok = torch.as_tensor(ok)

    def act(self, td):
        a = _pd_action(self.p, td.get("state").double(), self.q_goal)
        return a.clamp(-1, 1).to(td.get("state").dtype)


class StandInAPI:
    TeacherFactory = StandInFactory

    @staticmethod
    def make_teacher_policy(params, teacher_cfg, task):
        return StandInPolicy(params)


TINY = ["teacher=lqr", "labeller.backend=serial", "progress=false", "eval.teacher=false",
        "env.max_steps=30", "budget.demo_episodes=6", "budget.rollout_batch=6",
        "budget.dagger_episodes=4", "budget.epochs=2", "budget.eval_episodes=3",
        "budget.round_eval_episodes=3", "fit.batch_size=128", "student.widths=[32,32]",
        "budget.label_stride=1",
        ]


def config(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)


def run(tmp: Path, name: str, overrides, api=StandInAPI):
    cfg = config(TINY + list(overrides))
    cfg["run_dir"] = str(tmp / name)
    return train.run_pipeline(cfg, tmp / name, teacher_api=api), tmp / name


def _assert_run_outputs(run_dir: Path, summary: dict, ckpt: str):
    from hybridrl.policy import load_policy

    assert (run_dir / "checkpoints" / ckpt).exists()
    assert list((run_dir / "tb").glob("events.out.tfevents.*"))
    assert (run_dir / "config.yaml").exists()
    assert json.loads((run_dir / "summary.json").read_text())["algo"] == summary["algo"]
    obs = torch.randn(5, 14)
    a_pt = load_policy(run_dir / "export" / "student.pt2")(obs)
    a_ox = load_policy(run_dir / "export" / "student.onnx")(obs)
    assert a_pt.shape == (5, 4) and torch.allclose(a_pt, a_ox, atol=1e-5)


def _record_evaluations(mp) -> list:
    """Wrap ``algos.common.eval_student``: every call's (weights, episodes, seed, result)."""
    from hybridrl.algos import common as C

    calls, real = [], C.eval_student

    def recording(ctx, actor, episodes, seed, **kw):
        r = real(ctx, actor, episodes, seed, **kw)
        calls.append({"weights": {k: v.detach().clone() for k, v in actor.state_dict().items()},
                      "episodes": episodes, "seed": seed, "result": r})
        return r
    mp.setattr(C, "eval_student", recording)
    return calls


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    """bc -> dagger (seeded by BC's demos) -> td3bc and sac_finetune (on DAgger's aggregate)."""
    tmp = tmp_path_factory.mktemp("chain")
    out = {}
    # BC fits 60 epochs (still well under a second on its few samples): two would leave the
    # held-out error where an untrained student's is, and a test of the fit could not tell
    out["bc"] = run(tmp, "bc", ["algo=bc", "algo.demo_keep=all", "budget.epochs=60"])
    bc_data = out["bc"][0]["dataset"]
    out["dagger"] = run(tmp, "dagger", ["algo=dagger", f"algo.dataset_in={bc_data}",
                                        "budget.dagger_rounds=2", "algo.stop_on_plateau=false"])
    agg = out["dagger"][0]["dataset"]
    ck = Path(out["dagger"][1]) / "checkpoints" / "round_2.pt"
    with pytest.MonkeyPatch.context() as mp:  # TD3+BC's closed-loop scores, as they are taken
        out["td3bc_evals"] = _record_evaluations(mp)
        out["td3bc"] = run(tmp, "td3bc", ["algo=td3bc", f"algo.dataset_in={agg}",
                                          "algo.updates=20", "algo.log_every=10",
                                          "algo.batch_size=64", "algo.critic_widths=[32]",
                                          "algo.eval_every=10", "algo.eval_episodes=2",
                                          "algo.precision=bf16"])
    out["sac_finetune"] = run(tmp, "ft", ["algo=sac_finetune", f"algo.dataset_in={agg}",
                                          f"algo.actor_in={ck}", "algo.frames=60", "algo.envs=2",
                                          "algo.batch_size=32", "algo.warmup_updates=5",
                                          "algo.buffer_size=20000", "algo.critic_widths=[32]",
                                          "algo.utd=0.2", "algo.dwell_bonus=1.0"])
    return out


def test_bc_smoke_and_heldout_action_error(chain):
    from hybridrl.algos.fitting import split_by_episode
    from hybridrl.data import load_dataset
    from hybridrl.data import schema as S
    from hybridrl.policy import load_checkpoint

    s, d = chain["bc"]
    _assert_run_outputs(d, s, "bc.pt")
    assert s["demos"]["episodes"] == 6 and s["fit"]["epochs"] == 60
    assert s["evaluation"]["student_seed1000"]["episodes"] == 3
    # the held-out error is the saved student's on the held-out episodes (the fit's split and
    # clipped targets), and below that of predicting the training targets' mean: the fit learned
    data = load_dataset(s["dataset"])
    cfg = config(TINY + ["algo=bc"])
    tr, va = split_by_episode(data, cfg["fit"]["val_frac"], cfg["seed"])
    assert len(tr) and len(va) and s["fit"]["val_samples"] == len(va)
    clip = cfg["fit"]["target_clip"]
    target = data.get(S.TEACHER_ACTION).float().clamp(-clip, clip)
    actor, _ = load_checkpoint(d / "checkpoints" / "bc.pt")
    with torch.no_grad():
        pred = actor(data.get(S.OBS).float()[va])
    rms = float((pred - target[va]).pow(2).mean().sqrt())
    assert s["heldout_action_rms"] == pytest.approx(rms, rel=1e-5)
    mean_rms = float((target[tr].mean(0) - target[va]).pow(2).mean().sqrt())
    assert s["heldout_action_rms"] < 0.95 * mean_rms, (s["heldout_action_rms"], mean_rms)


def test_dagger_reads_bc_demos_and_aggregate_accounting(chain):
    from hybridrl.data import load_dataset

    s, d = chain["dagger"]
    _assert_run_outputs(d, s, "round_2.pt")
    bc_data = load_dataset(chain["bc"][0]["dataset"])
    r0 = load_dataset(d / "data" / "round_0")
    assert r0.batch_size == bc_data.batch_size  # BC's demonstrations seeded round 0
    assert torch.equal(r0["teacher_action"], bc_data["teacher_action"])
    # BC relabelled its demos with fresh solves: DAgger keeps them instead of solving again
    r0_info = json.loads((d / "data" / "round_0.json").read_text())
    assert r0_info["demo_labels"] == "kept" and r0_info["fresh_labels"] is True
    rounds = s["rounds"]
    assert [r["round"] for r in rounds] == [0, 1, 2]
    assert rounds[0]["aggregate"] == r0.batch_size[0]
    failed = 0
    for prev, r in zip(rounds, rounds[1:]):
        # the aggregate grows by exactly the labelled states minus the failed solves
        assert r["label_stride"] == 1 and r["requested"] == r["visited"]
        assert r["aggregate"] == prev["aggregate"] + r["visited"] - r["failed_solves"]
        assert r["labelled"] == r["visited"] - r["failed_solves"]
        dk = load_dataset(d / "data" / f"round_{r['round']}")
        assert dk.batch_size[0] == r["labelled"]
        assert (dk["round"] == r["round"]).all()
        failed += r["failed_solves"]
    assert failed > 0, "the stand-in teacher saturates on some states: failures must be counted"
    assert s["failed_solves"] == failed
    agg = load_dataset(s["dataset"])
    assert agg.batch_size[0] == rounds[-1]["aggregate"]
    # every label kept is a successful (unsaturated) stand-in solve at the stored state
    lab = StandInLabeller(__import__("hybridrl.plant.params", fromlist=["presets"]).presets(2)
                          .to_dict())
    dk = load_dataset(d / "data" / "round_1")
    a, ok = lab.label(dk["state"].double().numpy(), dk["goal_q"].double().numpy())
    assert ok.all()
    np.testing.assert_allclose(a, dk["teacher_action"].numpy(), atol=1e-5)


def test_td3bc_and_finetune_read_the_dagger_aggregate(chain):
    from hybridrl.policy import load_checkpoint

    s, d = chain["td3bc"]
    _assert_run_outputs(d, s, "td3bc.pt")
    assert s["transitions"] == chain["dagger"][0]["rounds"][-1]["aggregate"]
    assert s["updates"] == 20 and s["precision"] == "bf16"
    # the learning curve: the initial actor, then every eval_every updates, the last included;
    # each point is the protocol's score of the actor as it was at that update (on the curve's
    # eval_episodes goals of eval_seed), the last one the returned (saved) actor's
    assert [p["updates"] for p in s["curve"]] == [0, 10, 20]
    evals = [e for e in chain["td3bc_evals"] if e["seed"] == 90000]
    assert len(evals) == 3 and all(e["episodes"] == 2 for e in evals)
    assert s["curve"] == [{"updates": u, "success": e["result"]["success"]["rate"],
                           "collision": e["result"]["collision"]["rate"]}
                          for u, e in zip((0, 10, 20), evals)]
    w = [e["weights"] for e in evals]
    assert all(any(not torch.equal(a[k], b[k]) for k in a) for a, b in zip(w, w[1:]))  # trained
    saved = load_checkpoint(d / "checkpoints" / "td3bc.pt")[0].state_dict()
    assert all(torch.equal(saved[k], v) for k, v in w[-1].items())
    s, d = chain["sac_finetune"]
    _assert_run_outputs(d, s, "sac_finetune.pt")
    assert s["replay_seeded"] == chain["dagger"][0]["rounds"][-1]["aggregate"]
    assert s["training"]["frames"] >= 60
    # the critic warmed up first: exactly warmup_updates updates with the actor frozen
    assert s["training"]["first"]["frozen_updates"] == 5 < s["training"]["first"]["updates"]


@pytest.mark.parametrize("warmup", [5, 10_000])
def test_sac_finetune_stream_from_an_onnx_export(chain, tmp_path, warmup):
    """algo.collect=stream fine-tuning of an exported student: the first ``warmup_updates``
    updates leave the actor as cloned (with more warm-up than updates the fine-tuned export
    acts exactly as its source), and after the warm-up the actor moves."""
    from hybridrl.policy import load_policy

    src = Path(chain["dagger"][1]) / "export" / "student.onnx"
    s, d = run(tmp_path, f"fts{warmup}", [
        "algo=sac_finetune", f"algo.actor_in={src}", "algo.collect=stream", "algo.frames=240",
        "algo.envs=4", "algo.batch_size=32", f"algo.warmup_updates={warmup}",
        "algo.buffer_size=5000", "algo.critic_widths=[32]", "algo.flush_every=2",
        "algo.eval_every=120", "algo.eval_episodes=2", "algo.checkpoint_every=0"])
    tr = s["training"]
    assert tr["collect"] == "stream" and tr["frames"] >= 240 and tr["updates"] > 5
    assert tr["frozen_updates"] == min(warmup, tr["updates"])
    assert [p["frames"] for p in tr["curve"]][0] == 0  # the first point: the cloned actor
    obs = torch.randn(64, 14)
    a_src = load_policy(src)(obs)
    a_ft = load_policy(d / "export" / "student.onnx")(obs)
    if warmup > tr["updates"]:
        assert torch.allclose(a_src, a_ft, atol=1e-6)
    else:
        assert (a_src - a_ft).abs().max() > 1e-4


def test_sac_her_smoke_relabels(tmp_path):
    s, d = run(tmp_path, "sac", ["algo=sac_her", "algo.frames=60", "algo.envs=2",
                                 "algo.init_random_frames=30", "algo.batch_size=32",
                                 "algo.buffer_size=5000", "algo.critic_widths=[32]",
                                 "algo.utd=0.2", "env.obs_pressure=true"])
    from hybridrl.policy import load_policy

    assert (d / "checkpoints" / "sac_her.pt").exists()
    assert list((d / "tb").glob("events.out.tfevents.*"))
    pol = load_policy(d / "export" / "student.onnx")
    assert pol.metadata["obs_dim"] == 16  # 4N + 6 + N pressures
    assert pol(torch.randn(2, 16)).shape == (2, 4)
    assert s["training"]["updates"] > 0


def test_sac_her_joint_goals(tmp_path):
    s, d = run(tmp_path, "sacj", ["algo=sac_her", "algo.frames=40", "algo.envs=2",
                                  "algo.init_random_frames=20", "algo.batch_size=16",
                                  "algo.buffer_size=2000", "algo.critic_widths=[16]",
                                  "algo.utd=0.2", "algo.goal_space=joint"])
    from hybridrl.policy import load_policy

    pol = load_policy(d / "export" / "student.pt2")
    assert pol.metadata["goal_space"] == "joint" and pol.metadata["obs_dim"] == 14 - 3 + 4
    assert s["joint_goal_eval"]["episodes"] == 3 and "evaluation" not in s


def test_episode_stager_flushes_whole_episodes_in_order():
    """Envs that end at different steps: each flushed episode is whole, time-ordered, ends on
    its done flag, and the env's next episode starts at step 0."""
    from tensordict import TensorDict

    from hybridrl.algos.sac_her import EpisodeStager

    B, T = 3, 6
    lengths = [2, 4, 3]  # episode lengths of envs 0, 1, 2 (then they restart)
    mk = lambda t: TensorDict({"x": torch.tensor([[100.0 * b + t[b]] for b in range(B)])}, [B])
    st = EpisodeStager(mk([0] * B), T)
    t = [0] * B
    got = []
    for _ in range(8):
        done = torch.tensor([t[b] + 1 == lengths[b] for b in range(B)])
        eps, lens = st.add(mk(t), done)
        if eps is not None:
            got.append((eps, lens.tolist()))
        t = [0 if done[b] else t[b] + 1 for b in range(B)]
    first, lens = got[0]
    assert lens == [2] and first["x"].flatten().tolist() == [0.0, 1.0]
    assert first["step"].flatten().tolist() == [0, 1]
    # step 4: env 0's second episode and env 1's first end together, env-major
    eps4 = [g for g in got if len(g[1]) == 2][0]
    assert eps4[1] == [2, 4]
    assert eps4[0]["x"].flatten().tolist() == [0.0, 1.0, 100.0, 101.0, 102.0, 103.0]
    with pytest.raises(RuntimeError, match="past T"):
        st2 = EpisodeStager(mk([0] * B), 2)
        for _ in range(3):
            st2.add(mk([0] * B), torch.zeros(B, dtype=torch.bool))


def test_sac_her_stream_collects_updates_and_resumes(tmp_path):
    """algo.collect=stream: lock-step envs, whole episodes into the HER buffer, updates after
    each batched step, a learning curve; a resumed run continues from the checkpoint."""
    args = ["algo=sac_her", "algo.collect=stream", "algo.frames=240", "algo.envs=4",
            "env.max_steps=10", "algo.init_random_frames=40", "algo.batch_size=16",
            "algo.buffer_size=2000", "algo.critic_widths=[16]", "algo.updates_per_step=0.5",
            "algo.eval_every=120", "algo.eval_episodes=3", "algo.checkpoint_every=100",
            "algo.log_every=40", "algo.flush_every=2", "algo.keep_best=true"]
    s, d = run(tmp_path, "sacs", args)
    tr = s["training"]
    # keep_best: the kept point is the curve's best (its earliest maximum)
    best = max(tr["curve"], key=lambda pt: pt["success"])
    assert tr["kept"]["frames"] == best["frames"] and tr["kept"]["success"] == best["success"]
    assert tr["collect"] == "stream" and tr["frames"] >= 240
    assert tr["episodes"] >= 4 * 2 and tr["updates"] > 0
    assert [pt["frames"] for pt in tr["curve"]][:2] == [0, 120]
    from hybridrl.data import schema as S

    data = S.load_dataset(d / "data" / "sac_her_replay")
    ends = data["next", "done"].flatten().nonzero().flatten()
    assert int(ends[-1]) == data.batch_size[0] - 1  # the buffer holds whole episodes only
    ep, step = data["episode"].flatten(), data["step"].flatten()
    starts = torch.cat([torch.tensor([0]), ends[:-1] + 1])
    assert (step[starts] == 0).all() and (ep[starts].diff() == 1).all()
    # resume: the finished run's checkpoint (weights only) and buffer load; nothing is redone
    s2, _ = run(tmp_path, "sacs", args + ["resume=true"])
    assert s2["training"]["updates"] == tr["updates"] and s2["training"]["frames"] == tr["frames"]
    # a finished run may be extended: only the frame budget may change on resume
    with pytest.raises(train.ConfigError, match=r"algo\.lr \(run: 0\.0003, now: 0\.001\)"):
        run(tmp_path, "sacs", args + ["resume=true", "algo.lr=1e-3"])
    s3, _ = run(tmp_path, "sacs", [a for a in args if not a.startswith("algo.frames")]
                + ["algo.frames=320", "resume=true"])
    assert s3["training"]["frames"] >= 320 and s3["training"]["updates"] > tr["updates"]
    assert len(s3["training"]["curve"]) > len(tr["curve"])


def test_her_buffer_relabels_goal_and_reward():
    from hybridrl.algos.sac_her import GoalInput, make_her_buffer, prepare_batch
    from hybridrl.algos.common import rollout
    from hybridrl.envs import HybridArmEnv
    from hybridrl.eval.protocol import PolicyAdapter

    env = HybridArmEnv(2, batch_size=3, seed=0, max_steps=12)
    ro = rollout(env, PolicyAdapter(lambda o: torch.zeros(o.shape[0], 4)))
    cfg = config(["algo=sac_her", "algo.buffer_size=1000", "algo.her_ratio=1.0",
                  "algo.her_strategy=final", "algo.her_settle=none"])
    gi = GoalInput(env, "task")
    rb = make_her_buffer(cfg, env, gi)
    rb.extend(ro.data)
    b = rb.sample(16)
    # "final": the relabelled goal is the last achieved goal of the transition's episode
    ep = b["episode"].squeeze(-1)
    for i in range(16):
        last = ro.data[ro.data["episode"].squeeze(-1) == ep[i]][-1]
        assert torch.allclose(b["desired_goal"][i], last["next", "achieved_goal"])
    torch.testing.assert_close(b["next", "reward"], env.relabel_reward(b))
    pb = prepare_batch(b.clone(), gi)
    assert torch.allclose(pb["observation"][:, env.obs_layout["p_goal"]], b["desired_goal"])


def test_her_settle_exact_relabels_bonus_and_termination():
    """her_settle=exact: a relabelled transition settles the new goal iff its episode's last
    settle_steps achieved goals all lie within tol of it (checked here by a plain loop over
    the episode); the reward carries the bonus and terminated/done follow."""
    from hybridrl.algos.sac_her import (WINDOW, GoalInput, SettleRelabel, make_her_buffer,
                                        settle_window)
    from hybridrl.algos.common import rollout
    from hybridrl.envs import HybridArmEnv
    from hybridrl.eval.protocol import PolicyAdapter

    # the home action holds the arm still: its final achieved goal is settled for >= 20 steps
    env = HybridArmEnv(1, batch_size=2, seed=0, max_steps=60, settle_steps=5)
    home = env.home_action()
    ro = rollout(env, PolicyAdapter(lambda o: home.expand(o.shape[0], -1).clone()))
    data = ro.data
    data.set(WINDOW, settle_window(data, env.settle_steps))
    w, step, ach = data[WINDOW], data["step"].flatten(), data["next", "achieved_goal"]
    for i in range(data.batch_size[0]):  # the window against a loop over the episode
        for k in range(env.settle_steps):
            if step[i] >= k:
                assert torch.equal(w[i, k], ach[i - k])
            else:
                assert torch.isnan(w[i, k]).all()
    cfg = config(["algo=sac_her", "algo.buffer_size=1000", "algo.her_ratio=1.0",
                  "algo.her_strategy=final", "algo.her_settle=exact"])
    rb = make_her_buffer(cfg, env, GoalInput(env, "task"))
    assert isinstance(rb.reward_fn, SettleRelabel)
    rb.extend(data)
    b = rb.sample(64)
    g = b["desired_goal"]
    d = (b[WINDOW] - g.unsqueeze(1)).norm(dim=-1)
    expect = torch.tensor([[all(float(x) < env.tol for x in d[i])] for i in range(64)])
    assert expect.any() and not expect.all()  # both cases are exercised
    assert torch.equal(b["next", "settled"], expect)
    assert torch.equal(b["next", "terminated"], expect | b["next", "collision"])
    torch.testing.assert_close(b["next", "reward"], env.relabel_reward(b, expect))
    with pytest.raises(ValueError, match="contiguous"):
        settle_window(data[torch.tensor([0, 2, 3])], 3)


def test_task_normalization_and_the_critic_sharing_it():
    """obs_norm=task: positions take the goals' spread (p_ee and p_goal one map), x_slow's
    angles and lengths that of goal_q, velocities the data's; the critic reads the actor's
    encoding and statistics at call time without owning the actor's parameters."""
    from hybridrl.algos.sac_her import QNet, set_task_normalization
    from hybridrl.algos.common import rollout
    from hybridrl.envs import HybridArmEnv
    from hybridrl.eval.protocol import PolicyAdapter
    from hybridrl.policy import StudentActor

    env = HybridArmEnv(2, batch_size=8, seed=0, max_steps=20)
    g = torch.Generator().manual_seed(0)
    ro = rollout(env, PolicyAdapter(lambda o: torch.rand(o.shape[0], 4, generator=g) * 2 - 1))
    d = ro.data
    actor = StudentActor(env.obs_dim, 2, [16], goal_error=True)
    q = QNet(env.obs_dim, 4, [8], features=actor)
    obs, act = d["observation"][:5].float(), d["action"][:5]
    before = q(obs, act).detach()
    st = set_task_normalization(actor, d, env)
    lay, goals, gq = env.obs_layout, d["desired_goal"].double(), d["goal_q"].double()
    for blk in ("p_ee", "p_goal"):
        torch.testing.assert_close(st["mean"][lay[blk]].double(), goals.mean(0), rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(st["std"][lay[blk]].double(), goals.std(0), rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(st["std"][0].double(), gq[:, 0].std(), rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(st["std"][2].double(), gq[:, 1].std().clamp_min(1e-3), rtol=1e-4, atol=1e-7)
    vel = d["observation"][:, 1].double()  # theta_dot: the data's own spread
    torch.testing.assert_close(st["std"][1].double(), vel.std(), rtol=1e-4, atol=1e-7)
    assert torch.equal(actor.obs_mean, st["mean"])
    assert not torch.allclose(q(obs, act).detach(), before)  # read at call time
    n_mlp = sum(p.numel() for p in q.mlp.parameters())
    assert sum(p.numel() for p in q.parameters()) == n_mlp  # the actor is not a submodule


def test_region_sampler_rejects_outside_goals():
    from hybridrl.algos.common import RegionGoalSampler, goal_features
    from hybridrl.envs.goals import UniformGoalSampler
    from hybridrl.plant.params import presets

    p = presets(2)
    base = UniformGoalSampler(p)
    s = RegionGoalSampler(base, p, {"reach_max": 0.2, "bend_min": 1.2, "combine": "any"})
    g, q = s.sample(64, torch.Generator().manual_seed(0), dtype=torch.float64)
    f = goal_features(p, g, q)
    assert ((f["reach"] < 0.2) | (f["bend"] > 1.2)).all()
    g0, q0 = base.sample(400, torch.Generator().manual_seed(1), dtype=torch.float64)
    f0 = goal_features(p, g0, q0)
    assert not ((f0["reach"] < 0.2) | (f0["bend"] > 1.2)).all()  # the base has goals outside
    with pytest.raises(ValueError, match="hard_region"):
        RegionGoalSampler(base, p, {"reach_below": 0.3})


def test_beta_one_executes_the_teacher():
    from hybridrl.algos.common import rollout
    from hybridrl.envs import HybridArmEnv
    from hybridrl.eval.protocol import PolicyAdapter
    from hybridrl.plant.params import presets

    env = HybridArmEnv(2, batch_size=2, seed=3, max_steps=5)
    teacher = StandInPolicy(presets(2))
    ro = rollout(env, PolicyAdapter(lambda o: torch.zeros(o.shape[0], 4)), teacher=teacher,
                 beta=1.0, rng=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ro.data["action"], ro.data["teacher_action"])
    ro0 = rollout(env, PolicyAdapter(lambda o: torch.zeros(o.shape[0], 4)), teacher=teacher,
                  beta=0.0)
    assert (ro0.data["action"] == 0).all() and not (ro0.data["teacher_action"] == 0).all()


def test_checkpoint_selection_by_heldout_success(tmp_path, monkeypatch):
    from hybridrl.algos import common as C
    from hybridrl.policy import load_checkpoint

    # the held-out rollouts run as in a real fit, but the tiny student settles none of them;
    # the rates returned are scripted so that the selection shows: epoch 2 has the best, which
    # is neither the last epoch nor (validation MSE falls every epoch) the lowest-MSE one
    scripted = iter([0.5, 1.0, 0.5])
    seen = []  # (the rate returned, the actor's weights) at every selection call
    real = C.selection_fn

    def recording(ctx, cfg, seed):
        fn = real(ctx, cfg, seed)

        def score(actor):
            fn(actor)
            rate = next(scripted)
            seen.append((rate, {k: v.clone() for k, v in actor.state_dict().items()}))
            return rate
        return score

    monkeypatch.setattr(C, "selection_fn", recording)
    s, d = run(tmp_path, "sel", ["algo=bc", "algo.demo_keep=all", "budget.epochs=3",
                                 "fit.select=success", "fit.select_every=1",
                                 "fit.select_episodes=2", "eval.final=false"])
    hist = torch.load(d / "fits" / "bc.state", weights_only=True)["st"]["history"]
    rates = [h["select_success"] for h in hist]
    # one selection per epoch, its rate recorded; the best epoch is kept and saved
    assert rates == [r for r, _ in seen] == [0.5, 1.0, 0.5]
    assert s["fit"]["select_success"] == 1.0 and s["fit"]["best_epoch"] == 2
    saved = load_checkpoint(d / "checkpoints" / "bc.pt")[0].state_dict()
    assert all(torch.equal(saved[k], v) for k, v in seen[1][1].items())
    assert not all(torch.equal(saved[k], v) for k, v in seen[2][1].items())
    # among the epochs with the best held-out success, the lowest validation MSE is kept
    top = [h for h in hist if h["select_success"] == max(rates)]
    assert s["fit"]["best_epoch"] == min(top, key=lambda h: h["val_mse"])["epoch"]


def test_cosine_schedule_decays_to_lr_min_and_last_keeps_the_final_epoch(tmp_path):
    s, d = run(tmp_path, "cos", ["algo=bc", "algo.demo_keep=all", "budget.epochs=3",
                                 "fit.lr_schedule=cosine", "fit.lr_min=1e-5", "fit.select=last",
                                 "eval.final=false", "eval.export=false"])
    hist = torch.load(d / "fits" / "bc.state", weights_only=True)["st"]["history"]
    lrs = [h["lr"] for h in hist]
    assert lrs[0] < 1e-3 and lrs == sorted(lrs, reverse=True) and len(set(lrs)) == 3
    assert abs(lrs[-1] - 1e-5) < 1e-9
    assert s["fit"]["best_epoch"] == 3
    with pytest.raises(train.ConfigError, match="fit.lr_schedule"):
        train.validate(config(TINY + ["fit.lr_schedule=step"]))
    with pytest.raises(train.ConfigError, match="teacher.ik_starts"):
        train.validate(config(TINY + ["teacher.ik_starts=random"]))


def test_demo_relabelling_replaces_the_held_commands_by_fresh_solves(tmp_path):
    from hybridrl.data import load_dataset
    from hybridrl.plant.params import presets

    common = ["algo=bc", "algo.demo_keep=all", "eval.final=false", "eval.export=false",
              "algo.demo_noise=0"]
    s_ex, d_ex = run(tmp_path, "ex", common + ["algo.demo_labels=executed"])
    s_re, d_re = run(tmp_path, "re", common + ["algo.demo_labels=relabel"])
    ex, re = load_dataset(d_ex / "data" / "round_0"), load_dataset(d_re / "data" / "round_0")
    st = s_re["demos"]
    assert st["demo_labels"] == "relabel" and st["relabel_failed_solves"] > 0
    # the same rollouts; the failed (saturated) fresh solves are dropped and counted
    assert re.batch_size[0] == ex.batch_size[0] - st["relabel_failed_solves"]
    lab = StandInLabeller(presets(2).to_dict())
    a, ok = lab.label(re["state"].double().numpy(), re["goal_q"].double().numpy())
    assert ok.all()
    np.testing.assert_allclose(a, re["teacher_action"].numpy(), atol=1e-5)
    keep = torch.as_tensor(lab.label(ex["state"].double().numpy(), ex["goal_q"].double().numpy())[1])
    assert torch.equal(re["action"], ex["action"][keep])  # executed commands stay in "action"
    with pytest.raises(train.ConfigError, match="algo.demo_labels"):
        train.validate(config(TINY + ["algo=bc", "algo.demo_labels=fresher"]))
    with pytest.raises(train.ConfigError, match="algo.demo_noise"):
        train.validate(config(TINY + ["algo=bc", "algo.demo_labels=relabel", "algo.demo_noise=0.1"]))


def test_fresh_demonstrator_with_dart_noise_labels_clean_actions(tmp_path):
    """algo.demo_labels=fresh: the demonstrator's action at every kept state is the teacher's
    fresh label there (failed solves dropped), the plant received that label plus DART noise,
    and the noise scale stays within algo.demo_noise."""
    from hybridrl.data import load_dataset
    from hybridrl.plant.params import presets

    s, d = run(tmp_path, "fresh", ["algo=bc", "algo.demo_labels=fresh", "algo.demo_noise=0.2",
                                   "algo.demo_keep=all", "budget.demo_max_steps=20"])
    demos = s["demos"]
    assert demos["demonstrator"] == "fresh" and demos["noise"] == 0.2
    assert demos["solves"] > 0 and demos["fresh_labels"] is True
    data = load_dataset(d / "data" / "round_0")
    assert int(data["step"].max()) < 20  # the demonstrations' own episode budget
    assert data.batch_size[0] == demos["transitions"] == demos["solves"] - demos["failed_solves"]
    lab = StandInLabeller(presets(2).to_dict())
    a, ok = lab.label(data["state"].double().numpy(), data["goal_q"].double().numpy())
    assert ok.all(), "a failed solve's state was kept"
    np.testing.assert_allclose(a, data["teacher_action"].numpy(), atol=1e-5)
    gap = data["action"] - data["teacher_action"]
    assert gap.abs().max() > 1e-3, "no noise reached the plant"
    assert float(gap.std()) < 0.2  # per-episode std drawn in [0, 0.2], clipped to [-1, 1]


def test_rollout_noise_keeps_the_policy_action_as_label():
    from hybridrl.algos.common import rollout
    from hybridrl.algos.demos import DartNoise
    from hybridrl.envs.goal_env import HybridArmEnv
    from hybridrl.plant.params import presets

    p = presets(2)
    env = HybridArmEnv(p, batch_size=4, seed=0, max_steps=5)
    pol = StandInPolicy(p)
    ro = rollout(env, pol, noise=DartNoise(0.5, 4, torch.Generator().manual_seed(0)))
    assert (ro.data["action"].abs() <= 1).all()
    assert not torch.allclose(ro.data["action"], ro.data["teacher_action"])
    with pytest.raises(ValueError, match="demo_noise"):
        DartNoise(1.5, 4, torch.Generator())


def test_jacobian_labels_and_tube_augmentation(tmp_path):
    """algo.label_jacobian=true: every demonstration and DAgger label carries d a / d x_slow
    (here the stand-in's, exact by autograd), and fit.tube_radius fits on neighbours labelled
    a + J dx; a dataset without Jacobians is refused for the tube."""
    from hybridrl.algos.fitting import TUBE_SIGMA, Tube
    from hybridrl.data import load_dataset
    from hybridrl.plant.params import presets

    s, d = run(tmp_path, "jac", ["algo=dagger", "algo.demo_labels=fresh", "algo.demo_keep=all",
                                 "algo.label_jacobian=true", "budget.dagger_rounds=1",
                                 "algo.stop_on_plateau=false", "fit.tube_radius=0.5"])
    p = presets(2)
    lab = StandInLabeller(p.to_dict())
    for k in (0, 1):
        dk = load_dataset(d / "data" / f"round_{k}")
        _, J, ok = lab.label_with_jacobian(dk["state"].double().numpy(),
                                           dk["goal_q"].double().numpy())
        assert ok.all() and dk["label_jac"].shape == (dk.batch_size[0], 32)
        np.testing.assert_allclose(dk["label_jac"].numpy(), J.reshape(len(J), -1), rtol=1e-5,
                                   atol=1e-6)
    assert all(r["fit"]["tube_radius"] == 0.5 for r in s["rounds"])
    # the neighbours: x_slow moved, p_ee recomputed by FK, label moved by J dx
    dk = load_dataset(d / "data" / "round_0")
    obs, tgt = dk["observation"], dk["teacher_action"]
    tube = Tube(p, obs, tgt, dk["label_jac"], radius=0.5, clip=1.0)  # the stand-in clamps at 1
    idx = torch.arange(min(64, len(obs)))
    o2, t2 = tube.sample(idx, torch.Generator().manual_seed(0))
    dx = o2[:, :8] - obs[idx, :8]
    assert (dx.std(0) / (0.5 * torch.tensor(TUBE_SIGMA * 2))).mean().item() == pytest.approx(1, abs=0.3)
    from hybridrl.plant.kinematics import forward_kinematics

    q2 = o2[:, :8].view(-1, 2, 4)[..., [0, 2]].flatten(-2)
    torch.testing.assert_close(o2[:, 8:11], forward_kinematics(p, q2.double()).float(),
                               atol=1e-5, rtol=0)
    x2 = dk["state"][idx].clone().view(-1, 2, 6)
    x2[..., :4] = o2[:, :8].view(-1, 2, 4)
    a2, _ = lab.label(x2.view(-1, 12).double().numpy(), dk["goal_q"][idx].double().numpy())
    # the stand-in is affine in the state, so the first-order label is its exact label there
    np.testing.assert_allclose(t2.numpy(), a2, atol=1e-4)
    with pytest.raises(train.ConfigError, match="algo.label_jacobian"):
        train.validate(config(TINY + ["algo=bc", "fit.tube_radius=0.5"]))
