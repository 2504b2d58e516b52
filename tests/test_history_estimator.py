"""The history observation of the goal env, the estimator teacher's estimate along recorded
trajectories (``estimator_trace``) and its labels (``label(x, q_goal, d_hat)``), and a DAgger
run that distills the estimator teacher into a history student on perturbed training plants."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from hybridrl.algos import common as C
from hybridrl.data import schema as S
from hybridrl.envs.goal_env import HybridArmEnv
from hybridrl.plant import presets
from hybridrl.teachers.goal_teacher import (GoalLabeller, TeacherFactory, estimator_trace,
                                            make_teacher_policy)
from hybridrl.teachers.labeller import Labeller
from hybridrl.teachers.perturb import plant_for

torch.set_num_threads(1)


def test_history_env_specs_frames_and_partial_reset():
    env = HybridArmEnv(2, batch_size=3, seed=0, history=3, history_stride=2)
    check_env_specs(env)
    F = env.frame_dim
    assert F == 4 * 2 + 4 and env.obs_dim == 14 + 2 * F
    sl = env.obs_layout["history"]
    td = env.reset()
    x0 = td["state"].clone()
    # before the first step every past frame is the start state held by the home action
    frame0 = torch.cat([x0[:, env._slow], env.home_action()], -1)
    assert torch.allclose(td["observation"][:, sl], frame0.repeat(1, 2))
    g = torch.Generator().manual_seed(1)
    xs, acts = [x0], []
    for _ in range(4):
        a = torch.rand(3, 4, generator=g) * 2 - 1
        td["action"] = a
        td = env.step(td)["next"]
        xs.append(td["state"].clone())
        acts.append(a)
    # after 4 steps the observation holds the frames of steps 2 and 0 (lags 2 and 4)
    hist = td["observation"][:, sl].unflatten(-1, (2, F))
    for j, k in enumerate((2, 0)):
        assert torch.allclose(hist[:, j, :8], xs[k][:, env._slow], atol=1e-6)
        assert torch.allclose(hist[:, j, 8:], acts[k], atol=1e-6)
    # a partial reset restarts the history of that env only
    td["_reset"] = torch.tensor([[True], [False], [False]])
    out = env.reset(td)
    assert torch.allclose(out["observation"][0, sl], frame0[0].repeat(2))
    assert torch.equal(out["observation"][1:, sl], td["observation"][1:, sl])


def test_history_rejects_bad_values():
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="history"):
            HybridArmEnv(2, history=bad)
    with pytest.raises(ValueError, match="history_stride"):
        HybridArmEnv(2, history=2, history_stride=0)


def test_estimator_trace_matches_the_teacher_and_restarts_per_episode():
    """The estimate the gated estimator teacher held at each step of its own rollout is what
    estimator_trace computes from the recorded trajectory (LQR teacher, a payload plant)."""
    p = presets(2)
    teacher = make_teacher_policy(p, {"name": "lqr", "estimator": True, "gate_radius": 10.0})
    lab = GoalLabeller(p, {"name": "lqr"})
    # training rollouts draw admitted goals: the env's goal_q is the canonical posture
    sampler = C.AdmittedGoalSampler(HybridArmEnv(p).goal_sampler, lab.canonicalize)
    env = HybridArmEnv(plant_for(p, "payload0.25"), batch_size=3, seed=4, max_steps=12,
                       goal_sampler=sampler)
    seen = []
    act = teacher.act

    def recording_act(td):
        a = act(td)
        seen.append(teacher.estimator.value.clone())
        return a
    teacher.act = recording_act
    ro = C.rollout(env, teacher)
    d = ro.data
    q = d[S.STATE].double().unflatten(-1, (2, 6))[..., [0, 2]].flatten(-2)
    near = (d[S.ACHIEVED] - d[S.DESIRED]).norm(dim=-1) < 10.0
    tr = estimator_trace(p, q, d[S.GOAL_Q].double(), near, d[S.STEP].squeeze(-1) == 0)
    # the data are env-major: env b's step t is row b * T + t
    T = 12
    want = torch.stack(seen, 1).reshape(3 * T, -1)
    assert d.batch_size[0] == 3 * T
    assert torch.allclose(tr, want, rtol=1e-4, atol=1e-7)
    assert tr.abs().max() > 0
    # outside the gate nothing integrates; the sum restarts where an episode starts
    z = estimator_trace(p, q, d[S.GOAL_Q].double(), torch.zeros_like(near),
                        d[S.STEP].squeeze(-1) == 0)
    assert torch.equal(z, torch.zeros_like(z))
    K = torch.tensor([5.0, 5000.0] * 2, dtype=torch.float64)
    first = 0.005 * K * (q[T] - d[S.GOAL_Q][T].double())  # env 1's first step: a fresh sum
    assert torch.allclose(tr[T], first)
    start = torch.zeros(3 * T, dtype=torch.bool)
    with pytest.raises(ValueError, match="start"):
        estimator_trace(p, q, d[S.GOAL_Q].double(), near, start)


def test_labels_with_d_hat_subtract_the_estimate_and_pass_through_the_pool():
    p = presets(2)
    lab = GoalLabeller(p, {"name": "lqr"})
    env = HybridArmEnv(p, batch_size=4, seed=2)
    td = env.reset()
    x, qg = td["state"].double().numpy(), td["goal_q"].double().numpy()
    a0, _ = lab.label(x, qg)
    az, _ = lab.label(x, qg, np.zeros_like(qg))
    assert np.allclose(a0, az)
    d = np.zeros_like(qg)
    d[:, 1::2] = -5.0  # a sag estimate on the bellows (N): more pressure feedforward
    ad, _ = lab.label(x, qg, d)
    assert (ad[:, 1::2] > a0[:, 1::2] + 1e-3).all()
    assert np.allclose(ad[:, 0::2], a0[:, 0::2], atol=1e-9)
    with pytest.raises(ValueError, match="d_hat"):
        lab.label(x, qg, d[:2])
    pool = Labeller(TeacherFactory(p.to_dict(), {"name": "lqr"}), backend="serial", chunk_size=3)
    r = pool.label(x, qg, d)
    assert np.allclose(r.action, ad)
    assert np.allclose(pool.label(x, qg).action, a0)


def test_dagger_distills_the_estimator_teacher_into_a_history_student(tmp_path):
    from test_algos import run

    from hybridrl.policy import load_policy

    summary, rd = run(tmp_path, "hist", [
        "algo=dagger", "budget.dagger_rounds=1", "teacher.estimator=true",
        "algo.demo_labels=relabel", "algo.demo_noise=0",
        "teacher.gate_radius=0.5", "env.history=3", "env.history_stride=2",
        "env.train_plants=[nominal,payload0.25]", "budget.rollout_batch=3",
        "algo.demo_keep=all", "algo.stop_on_plateau=false"], api=None)
    demos = S.load_dataset(rd / "data" / "round_0")
    assert S.D_HAT in demos.keys() and demos[S.D_HAT].abs().max() > 0
    assert demos[S.OBS].shape[-1] == 14 + 2 * 12
    r1 = S.load_dataset(rd / "data" / "round_1")
    assert S.D_HAT in r1.keys()
    assert C.read_json(rd / "data" / "round_0.json")["plants"] == {"nominal": 3,
                                                                    "payload0.25": 3}
    meta = load_policy(summary["export"]["onnx"]).metadata
    assert meta["obs_options"]["history"] == 3 and meta["obs_dim"] == 38


def test_history_of_states_only_and_variant_parsing():
    from scriptload import load_script

    env = HybridArmEnv(2, batch_size=2, seed=0, history=3, history_stride=1,
                       history_actions=False)
    check_env_specs(env)
    assert env.frame_dim == 8 and env.obs_dim == 14 + 2 * 8
    td = env.reset()
    x0 = td["state"].clone()
    td["action"] = torch.full((2, 4), 0.3)
    td = env.step(td)["next"]
    sl = env.obs_layout["history"]
    assert torch.allclose(td["observation"][:, sl][:, :8], x0[:, env._slow])
    hs = load_script("scripts/experiments/history_student.py", "history_student")
    assert hs.parse_variant("h5:5:4") == ("h5", 5, 4, True)
    assert hs.parse_variant("h5s:5:4:states") == ("h5s", 5, 4, False)
    for bad in ("h5", "h5:0:4", "h5:5:4:acts", "h5:x:4"):
        with pytest.raises(ValueError, match="variant"):
            hs.parse_variant(bad)


def test_history_student_table_merges_reference_rows_and_variants():
    from scriptload import load_script

    hs = load_script("scripts/experiments/history_student.py", "history_student")

    def row(k, n, c=0):
        return {"pooled": {"success": {"rate": k / n, "low": 0.1, "high": 0.9},
                           "collision": {"rate": c / n}, "episodes": n}}
    ref = {"results": {"student": {"nominal": row(8, 10)}, "teacher": {"nominal": row(9, 10)}},
           "supplementary": [
               {"teacher_estimator_cfg": {"gate_radius": 0.06},
                "results": {"teacher_estimator": {"payload0.10": row(1, 10)}}},
               {"teacher_estimator_cfg": {"gate_radius": 0.03},
                "results": {"teacher_estimator": {"payload0.10": row(7, 10)}}}]}
    rows = hs.collect(ref, {"h5": {"results": {"student": {"nominal": row(5, 10, 1)}}}})
    assert rows["frozen student (nominal teacher)"]["nominal"]["success"] == 0.8
    assert rows["teacher_estimator"]["payload0.10"]["success"] == 0.7  # the default gate only
    assert rows["h5"]["nominal"]["collision"] == 0.1
    md = hs.table(rows, ["nominal", "payload0.10"])
    assert "| h5 | 50.0 % [10.0, 90.0], coll. 10.0 % | - |" in md


def test_history_student_dry_run_passes_overrides_to_every_train_call(capsys):
    from scriptload import load_script

    hs = load_script("scripts/experiments/history_student.py", "history_student")
    ref = Path(__file__).resolve().parents[1] / "docs" / "robustness_n2.json"
    hs.main(["arm=n2", "run_dir=runs/h", f"teacher_from={ref}", "variants=[h1:1:1,h5s:5:4:states]",
             "dry_run=true", "train=[labeller.backend=ray]"])
    lines = capsys.readouterr().out.strip().splitlines()
    trains = [ln for ln in lines if "train.py" in ln]
    assert len(trains) == 2 and all(ln.endswith("labeller.backend=ray") for ln in trains)
    assert "env.history_actions=false" in trains[1] and "env.history=5" in trains[1]
    assert sum("robustness.py" in ln and "teacher_from=" in ln for ln in lines) == 2
