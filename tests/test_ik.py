import pytest
import torch

from hybridrl.plant import forward_kinematics, presets
from hybridrl.teachers.ik import (IKConfig, canonicalize_first, canonicalize_pressure_aware,
                                  feasibility_box, holding_feasible, solve_ik)


def _goals(p, G, seed):
    g = torch.Generator().manual_seed(seed)
    lo, hi = feasibility_box(p)
    q = lo + (hi - lo) * torch.rand(G, p.nq, generator=g, dtype=torch.float64)
    return forward_kinematics(p, q)


def test_ik_reaches_goal_within_box():
    p = presets(3)
    goals = _goals(p, 24, 0)
    c = canonicalize_first(p, goals)
    assert c.ok.float().mean() > 0.9
    lo, hi = feasibility_box(p)
    ok = c.ok
    assert ((c.q[ok] >= lo - 1e-12) & (c.q[ok] <= hi + 1e-12)).all()
    err = (forward_kinematics(p, c.q[ok]) - goals[ok]).norm(dim=-1)
    assert (err < IKConfig().tol).all()


def test_canonical_posture_is_a_function_of_the_goal():
    p = presets(3)
    goals = _goals(p, 12, 1)
    a = canonicalize_first(p, goals)
    b = canonicalize_first(p, goals.flip(0)[3:])  # other batch composition and order
    assert torch.equal(a.q.flip(0)[3:], b.q)
    c = canonicalize_first(p, goals[5:6])  # batch of one
    assert torch.equal(a.q[5:6], c.q)


def test_pressure_aware_prefers_low_pressure():
    p = presets(3)
    goals = _goals(p, 16, 2)
    cfg = IKConfig()
    pa = canonicalize_pressure_aware(p, goals, cfg)
    first = canonicalize_first(p, goals, cfg)
    both = pa.ok & first.ok
    # the chosen posture never holds at a higher peak pressure than the p_low bound when the
    # N = 2 rule's posture already does, and is otherwise the lowest-pressure candidate
    pa_max = pa.P0.max(-1).values
    assert (pa_max[both] <= torch.maximum(first.P0.max(-1).values[both],
                                          torch.full_like(pa_max[both], cfg.p_low))).all()
    # deterministic
    again = canonicalize_pressure_aware(p, goals, cfg)
    assert torch.equal(pa.q, again.q)
    # every posture below p_low is holdable within the 80 % limits
    low = pa.ok & (pa_max < cfg.p_low)
    assert holding_feasible(p, pa.q[low], 0.8).all()


def test_unreachable_goal_is_rejected():
    p = presets(2)
    far = torch.tensor([[1.0, 0.0, 0.2]], dtype=torch.float64)
    c = canonicalize_first(p, far)
    assert not c.ok.any() and c.candidate.item() == -1


def test_solve_ik_respects_box_under_projection():
    p = presets(2)
    lo, hi = feasibility_box(p)
    goal = forward_kinematics(p, hi.unsqueeze(0)) * 1.5  # beyond reach: pushes every bound
    q, err, conv = solve_ik(p, goal, torch.tensor([0.0, p.L_rest] * 2, dtype=torch.float64), lo, hi)
    assert ((q >= lo) & (q <= hi)).all() and not conv.any()


def test_yaw_starts_at_n2_extend_the_home_rule_without_changing_it():
    """teacher.ik_starts=yaw at N = 2: the first start is home, so every goal home admits keeps
    its posture, and goals home rejects can still be admitted from the other base-yaw starts."""
    from hybridrl.teachers.goal_teacher import canonicalize
    from hybridrl.teachers.ik import yaw_start_configs

    p = presets(2)
    assert torch.equal(yaw_start_configs(p)[0], torch.tensor([0.0, p.L_rest] * 2,
                                                             dtype=torch.float64))
    # goals behind the base (yaw near pi): out of reach of the projected solver from home
    lo, hi = feasibility_box(p)
    g = torch.Generator().manual_seed(3)
    q = lo + (hi - lo) * torch.rand(64, p.nq, generator=g, dtype=torch.float64)
    q[:32, 0] = torch.pi * (0.85 + 0.1 * torch.rand(32, generator=g, dtype=torch.float64))
    goals = forward_kinematics(p, q)
    qh, okh = canonicalize(p, goals, "first", starts="home")
    qy, oky = canonicalize(p, goals, "first", starts="yaw")
    q0, ok0 = canonicalize(p, goals, "first")  # None: the paper's rule, home at N = 2
    assert torch.equal(okh, ok0) and torch.equal(qh[okh], q0[ok0])
    assert (oky | ~okh).all() and torch.equal(qy[okh], qh[okh])
    assert oky.sum() > okh.sum()
    err = (forward_kinematics(p, qy[oky]) - goals[oky]).norm(dim=-1)
    assert (err < IKConfig().tol).all()


def test_best_residual_admission_admits_goals_just_outside_the_box():
    """Raw N = 2 goals drawn with both bellows near L_max lie a few mm outside the IK's box (its
    lengths end at the 80 % holdable ceiling, 76.6-76.9 mm): no start converges to 1 mm, so the
    paper's rule rejects them (the teacher then regulates home and fails).  With accept_tol the
    lowest-residual candidate is admitted; converged goals keep their posture and goals far out of
    reach stay rejected."""
    from dataclasses import replace

    from hybridrl.teachers.ik import yaw_start_configs

    p = presets(2)
    q_raw = torch.tensor([[0.534, 0.078, 0.06, 0.078], [0.912, 0.078, 0.245, 0.078],
                          [0.3, 0.065, -0.9, 0.07]], dtype=torch.float64)
    goals = torch.cat([forward_kinematics(p, q_raw),
                       torch.tensor([[1.0, 0.0, 0.2]], dtype=torch.float64)])
    cfg = IKConfig()
    st = yaw_start_configs(p, cfg)
    paper = canonicalize_first(p, goals, cfg, starts=st)
    best = canonicalize_first(p, goals, replace(cfg, accept_tol=0.005), starts=st)
    assert paper.ok.tolist() == [False, False, True, False]
    assert best.ok.tolist() == [True, True, True, False]
    assert ((best.err[:2] > cfg.tol) & (best.err[:2] < 0.005)).all()
    err = (forward_kinematics(p, best.q[:2]) - goals[:2]).norm(dim=-1)
    torch.testing.assert_close(err, best.err[:2])
    lo, hi = feasibility_box(p, cfg)
    assert ((best.q[:3] >= lo) & (best.q[:3] <= hi)).all()
    assert torch.equal(best.q[2], paper.q[2]) and best.candidate[2] == paper.candidate[2]
    with pytest.raises(ValueError, match="accept_tol"):
        IKConfig(accept_tol=-1e-3)
