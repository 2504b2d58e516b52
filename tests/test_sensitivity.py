"""Sensitivity labels: the MPC teacher's Jacobian d action / d x_slow (``GoalLabeller.
label_with_jacobian``, the QP part ``StageQP.sensitivity``) against central finite differences
of fresh solves, on states near teacher trajectories."""

import numpy as np
import pytest
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.plant import presets
from hybridrl.teachers.goal_teacher import GoalLabeller, make_teacher_policy
from hybridrl.teachers.sensitivity import feedforward_jacobian

torch.set_num_threads(1)

# central-difference steps per slow component [theta (rad), theta' (rad/s), L (m), L' (m/s)]
FD_STEP = np.array([1e-6, 1e-5, 1e-7, 1e-6])
# perturbation scale of the states around the rollouts (the probe's r = 1 scale, here r = 0.5)
SPREAD = np.array([0.02, 0.2, 2e-3, 0.02])
# |J - J_fd| <= RTOL |J_fd| + ATOL per (state, component), max over the 2N action channels
# (ATOL in normalized action per unit of the component: rad, rad/s, m, m/s).  Measured on these
# states: relative errors <= 1.2e-5 (N = 2) and 6e-6 (N = 3), 3e-7 with hysteresis
# compensation; a wrong kPa scale, a flipped sign of dx_0 or d_aff, a dropped d_aff or
# feedforward term each put 12 to 190 entries far outside these bounds.
RTOL = 1e-4
ATOL = 1e-4


def _slow_index(n):
    return np.array([6 * i + j for i in range(n) for j in range(4)])


def _states(n, task, B, seed, steps=(2, 10, 25, 40), r=0.5):
    """States of B teacher rollouts at ``steps``, each perturbed by r * SPREAD (Gaussian) on its
    slow components (lengths kept inside the box), grouped by goal -> (x [M, 6N], q_goal)."""
    p = presets(n)
    kw = {"goal_sampler": GOAL_SAMPLERS[task](p)} if task != "raw" else {}
    env = HybridArmEnv(p, batch_size=B, seed=seed, **kw)
    # the paper's MPC (no inertia scaling) drives the rollouts: its approach swings saturate the
    # torques more often, so that states with active input boxes are among those compared; the
    # labeller's Jacobian (the goal teacher's default, inertia scaling on) is checked there
    # (the paper's IK starts, ik_starts=null: the states these bounds were set on)
    pol = make_teacher_policy(p, {"name": "mpc", "inertia_scaling": False, "ik_starts": None},
                              task)
    td = env.reset()
    pol.reset(td)
    xs, qs = [], []
    for t in range(max(steps) + 1):
        if t in steps:
            xs.append(td.get("state").double().numpy().copy())
            qs.append(pol.q_goal.numpy().copy())
        td.set("action", pol.act(td).to(env.dtype))
        td = env.step(td).get("next")
    x, q = np.stack(xs, 1).reshape(-1, p.nx), np.stack(qs, 1).reshape(-1, p.nq)  # env-major
    rng = np.random.default_rng(seed)
    idx = _slow_index(n)
    x[:, idx] += r * np.tile(SPREAD, n) * rng.standard_normal((len(x), idx.size))
    x[:, 2::6] = np.clip(x[:, 2::6], p.L_min + 1e-5, p.L_max - 1e-5)
    return p, x, q


def _active_key(s):
    return None if s is None or not s.ok else b"".join(np.packbits(a).tobytes() for a in s.active)


def _compare(lab, x, q, d_hat=None):
    """Analytic vs central-difference Jacobian.  -> dict of per-(state, component) arrays."""
    n = lab.p.n
    a, J, ok, sens = lab.label_with_jacobian(x, q, d_hat, info=True)
    a_plain, ok_plain = lab.label(x, q, d_hat)
    # the same QPs, reached with a different solver history (set up in the first call, updated
    # in the second), which PIQP's solutions reflect at round-off level (3e-12 at tau = 0.999)
    np.testing.assert_allclose(a, a_plain, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(ok, ok_plain)
    assert np.isfinite(J[ok]).all()
    idx, h = _slow_index(n), np.tile(FD_STEP, n)
    J_fd = np.zeros_like(J)
    same = np.zeros((len(x), 4 * n), dtype=bool)  # active set unchanged over the +/- solves
    key0 = [_active_key(s) for s in sens]
    for k in range(4 * n):
        xp, xm = x.copy(), x.copy()
        xp[:, idx[k]] += h[k]
        xm[:, idx[k]] -= h[k]
        ap, _, okp, sp = lab.label_with_jacobian(xp, q, d_hat, info=True)
        am, _, okm, sm = lab.label_with_jacobian(xm, q, d_hat, info=True)
        J_fd[:, :, k] = (ap - am) / (2 * h[k])
        same[:, k] = [ok[m] and okp[m] and okm[m] and key0[m] is not None
                      and _active_key(sp[m]) == key0[m] == _active_key(sm[m])
                      for m in range(len(x))]
    err = np.abs(J - J_fd).max(1)  # [M, 4N]
    scale = np.abs(J_fd).max(1)
    n_active = np.array([sum(int(a.sum()) for a in s.active) if s is not None else 0
                         for s in sens])
    return dict(J=J, J_fd=J_fd, err=err, scale=scale, same=same, ok=ok, sens=sens,
                n_active=n_active, atol=ATOL)


@pytest.mark.parametrize("n, task, B", [(2, "raw", 6), (3, "widened", 4)])
def test_jacobian_matches_central_differences(n, task, B, record_property):
    p, x, q = _states(n, task, B, seed=3)
    lab = GoalLabeller(p, {"name": "mpc"})
    r = _compare(lab, x, q)
    same, err, scale = r["same"], r["err"], r["scale"]
    record_property("entries_compared", int(same.sum()))
    record_property("entries_skipped_active_set_changed", int((~same).sum()))
    record_property("states_with_active_constraints_compared",
                    int((same.all(1) & (r["n_active"] > 0)).sum()))
    assert r["ok"].all()
    # entries whose active set changed between the +/- solves are skipped; enough remain, and
    # states with active constraints (saturated inputs over the horizon) are among them
    compared_states = same.all(1)
    assert same.mean() > 0.8, f"only {same.sum()} of {same.size} entries compared"
    assert compared_states.sum() >= 0.75 * len(x)
    assert (compared_states & (r["n_active"] > 0)).sum() >= 3
    bad = same & (err > RTOL * scale + r["atol"])
    assert not bad.any(), (f"{bad.sum()} entries off; worst relative "
                           f"{(err / (scale + 1e-300))[same].max():.2e}")


def test_hysteresis_compensation_and_disturbance_estimate():
    """The feedforward then depends on L (and so do the QP's input bounds, in kPa inside)."""
    p, x, q = _states(2, "raw", 3, seed=5, steps=(10, 40))
    lab = GoalLabeller(p, {"name": "mpc", "hysteresis_comp": True})
    x[:, 5::6] = np.random.default_rng(0).uniform(-0.8, 0.8, (len(x), p.n))  # Bouc-Wen z
    d_hat = np.tile([0.05, 30.0], p.n) * np.random.default_rng(1).standard_normal((len(x), p.nq))
    r = _compare(lab, x, q, d_hat)
    same = r["same"]
    assert r["ok"].all() and same.mean() > 0.8
    assert not (same & (r["err"] > RTOL * r["scale"] + r["atol"])).any()
    # the feedforward's L-dependence (in the pressure rows' L columns) is far above the
    # comparison's tolerance on compared entries: leaving it out would fail above
    J_ff = feedforward_jacobian(lab.controller, torch.as_tensor(q), torch.as_tensor(x))
    J_ff_a = np.abs(J_ff * np.tile([1 / p.tau_max, 2 / p.P_max], p.n)[:, None]).max(1)
    assert (same & (J_ff_a > 10 * (RTOL * r["scale"] + r["atol"]))).any()


def test_first_order_model_predicts_a_fresh_solve():
    p, x, q = _states(2, "raw", 6, seed=3)
    lab = GoalLabeller(p, {"name": "mpc"})
    a, J, ok = lab.label_with_jacobian(x, q)
    rng = np.random.default_rng(2)
    idx = _slow_index(p.n)
    d = 0.1 * np.tile(SPREAD, p.n) * rng.standard_normal((len(x), idx.size))
    xp = x.copy()
    xp[:, idx] += d
    a1, ok1 = lab.label(xp, q)
    assert ok.all() and ok1.all()
    e1 = np.abs(a1 - np.clip(a + np.einsum("mjk,mk->mj", J, d), -1, 1)).max(-1)
    e0 = np.abs(a1 - a).max(-1)
    # measured: medians 3e-6 against 1.6e-3, the first order closer on every state
    assert np.median(e1) < 0.01 * np.median(e0)
    assert (e1 <= e0).mean() >= 0.95


def test_failed_solve_gives_nan_jacobian():
    p, x, q = _states(2, "raw", 2, seed=3, steps=(10,), r=0.0)
    lab = GoalLabeller(p, {"name": "mpc"})

    def invert_for_env_1(env, qp):  # inverted bounds: an infeasible QP (hard and soft)
        qp.bounds_hook = (lambda xl, xu: xu.__setitem__(0, xl[0] - 1)) if env == 1 else None

    lab.controller.qp_hook = invert_for_env_1
    q[:] = q[0]  # one goal: envs 0 and 1 of one group
    a, J, ok = lab.label_with_jacobian(x, q)
    assert ok.tolist() == [True, False]
    assert np.isfinite(J[0]).all() and np.isnan(J[1]).all()


def test_lqr_teacher_has_no_jacobian():
    p = presets(2)
    lab = GoalLabeller(p, {"name": "lqr"})
    with pytest.raises(ValueError, match="MPC teacher"):
        lab.label_with_jacobian(np.zeros((1, p.nx)), np.zeros((1, p.nq)))
