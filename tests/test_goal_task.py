"""Goal distributions, the goal-reaching teacher and its labels."""

import pickle

import numpy as np
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.envs.goals import NarrowGoalSampler, WidenedGoalSampler
from hybridrl.plant import forward_kinematics, presets
from hybridrl.teachers.goal_teacher import TeacherFactory, make_teacher_policy
from hybridrl.teachers.ik import IKConfig, feasibility_box, holding_feasible


def test_narrow_and_widened_goals_are_admitted_by_their_canonical_posture():
    p = presets(3)
    g = torch.Generator().manual_seed(0)
    for cls in (NarrowGoalSampler, WidenedGoalSampler):
        s = cls(p)
        goal, q = s.sample(6, g, dtype=torch.float64)
        assert goal.shape == (6, 3) and q.shape == (6, 6)
        # q_goal is Canon(p_goal): it reaches the goal, lies in the box and holds within 80 %
        assert ((forward_kinematics(p, q) - goal).norm(dim=-1) < IKConfig().tol).all()
        lo, hi = feasibility_box(p)
        assert ((q >= lo - 1e-12) & (q <= hi + 1e-12)).all()
        assert holding_feasible(p, q, 0.8).all()
        st = s.stats
        assert st["admitted"] >= 6 and st["drawn"] == st["admitted"] + st["ik_rejected"] + st["not_holdable"]


def test_label_equals_the_policy_first_action_and_factory_pickles():
    p = presets(2)
    env = HybridArmEnv(p, batch_size=3, seed=5)
    td = env.reset()
    for name in ("lqr", "mpc"):
        pol = make_teacher_policy(p, {"name": name}, "raw")
        pol.reset(td)
        a_pol = pol.act(td).double().numpy()
        fac = pickle.loads(pickle.dumps(TeacherFactory(p.to_dict(), {"name": name})))
        lab = fac()
        a, ok = lab.label(td.get("state").double().numpy(), pol.q_goal.numpy())
        assert ok.all()
        np.testing.assert_allclose(a, a_pol, atol=1e-5)
        assert (np.abs(a) <= 1).all()
