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


def test_teacher_admits_the_nearest_posture_and_refuses_bad_keys():
    """The goal teacher's default best-residual IK admission (``teacher.ik_accept_tol``, 5 mm):
    a raw goal with both bellows near L_max (outside the IK's box) is admitted by default and
    regulated home under the paper's rule (``ik_accept_tol=0``); bad values are refused naming
    the key."""
    import pytest
    from tensordict import TensorDict

    from hybridrl.teachers.ik import home

    p = presets(2)
    goal = forward_kinematics(p, torch.tensor([[0.534, 0.078, 0.06, 0.078]], dtype=torch.float64))
    td = TensorDict({"desired_goal": goal.float()}, batch_size=[1])
    for tol, admitted in ((None, True), (0, False)):
        cfg = {"ik_starts": "yaw"} if tol is None else {"ik_starts": "yaw", "ik_accept_tol": tol}
        pol = make_teacher_policy(p, cfg, "raw")
        pol.reset(td)
        assert bool(pol.goal_ok[0]) == admitted
        d = (forward_kinematics(p, pol.q_goal) - goal).norm(dim=-1).item()
        if admitted:
            assert 0.001 < d < 0.005
        else:  # regulated home (a teacher failure in the protocol)
            assert torch.equal(pol.q_goal[0], home(p)) and d > 0.02
    for bad in ({"ik_accept_tol": 0.05}, {"ik_accept_tol": -1}, {"ik_accept_tol": "5mm"},
                {"inertia_scaling": "yes"}):
        with pytest.raises(ValueError, match=list(bad)[0]):
            make_teacher_policy(p, bad, "raw")
