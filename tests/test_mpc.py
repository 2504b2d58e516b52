"""Two-timescale MPC on PIQP: LQ equivalence, constraints, closed loop, failures, backends."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import torch

from hybridrl.actions import action_to_commands
from hybridrl.plant import collision_report, step
from hybridrl.plant.kinematics import touching_angle
from hybridrl.plant.linearize import discretize, equilibrium_state, holding_inputs, linearize_slow
from hybridrl.plant.params import presets
from hybridrl.teachers.mpc import TwoTimescaleMPC

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)

P3 = presets(3)
TARGET = torch.tensor([[0.4, 0.064, 0.5, 0.062, -0.3, 0.066]], dtype=torch.float64)


def _state_at(p, q, dq=None, dqd=None):
    """Equilibrium state at q [1, 2N] (holding pressure), optionally displaced by dq, dqd."""
    x, _ = equilibrium_state(p, q)
    s = x.clone().unflatten(-1, (p.n, 6))
    if dq is not None:
        s[..., 0] += dq[..., 0::2]
        s[..., 2] += dq[..., 1::2]
    if dqd is not None:
        s[..., 1] += dqd[..., 0::2]
        s[..., 3] += dqd[..., 1::2]
    return s.flatten(-2)


def _slow(p, x):
    return x.unflatten(-1, (p.n, 6))[..., :4].flatten(-2)


def _riccati_first_gain(Ad, Bd, Q, R, Qf, H):
    """Finite-horizon LQ by the backward Riccati recursion: K_0 with u_0 = -K_0 x_0."""
    P = Qf
    K = None
    for _ in range(H):
        K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
        P = Q + Ad.T @ P @ (Ad - Bd @ K)
    return K


def test_act_and_reset_behave_as_the_controller_interface():
    """``Controller`` by behaviour (isinstance on the runtime-checkable Protocol checks only the
    method names): act on real states gives u [B, 2N] float64 within the actuator limits, the
    holding input at an equilibrium that is its own target; act_normalized lies in [-1, 1] and
    maps back to the held commands; reset clears what the calls left (held commands, the outer
    step's phase, the previous target), so the same input after it gives the same output."""
    p = P3
    # reference_preview: the previous target matters (a moving reference); relin_tol below
    # every target change here: each outer step linearizes at its own target (reset keeps a
    # solver that is still within relin_tol of the next target, by design)
    mpc = TwoTimescaleMPC(p, reference_preview=True, relin_tol=(1e-3, 1e-5))
    q0 = torch.tensor([[0.0, 0.064, 0.3, 0.066, -0.2, 0.062],
                       [0.4, 0.064, 0.5, 0.062, -0.3, 0.066]], dtype=torch.float64)
    x, _ = equilibrium_state(p, q0)
    far = torch.tensor([[2.5, 0.075, 1.2, 0.075, -1.0, 0.058]] * 2, dtype=torch.float64)
    mpc.reset(2)
    u = mpc.act(x, TARGET.expand(2, -1))
    assert u.shape == (2, 2 * p.n) and u.dtype == torch.float64 and torch.isfinite(u).all()
    assert (u[:, 0::2].abs() <= p.tau_max).all() and (u[:, 1::2].abs() <= p.mdot_max).all()
    assert ((mpc.last_P_cmd >= 0) & (mpc.last_P_cmd <= p.P_max)).all()
    assert torch.equal(u[:, 0::2], mpc.last_tau)  # u carries the held torque
    # an arm at rest at its target: the holding input, and (P_cmd = P) no valve flow
    mpc.reset(2)
    u_hold = mpc.act(x, q0)
    tau0, P0 = holding_inputs(p, q0)
    assert torch.allclose(u_hold[:, 0::2], tau0, atol=1e-6 * p.tau_max, rtol=0)
    assert torch.allclose(mpc.last_P_cmd, P0, atol=1e-6 * p.P_max, rtol=0)
    assert u_hold[:, 1::2].abs().max() < 1e-6 * p.mdot_max
    # a target far outside the box saturates the torque, clipped to tau_max
    mpc.reset(2)
    u_far = mpc.act(x, far)
    assert (u_far[:, 0::2].abs() <= p.tau_max).all()
    assert torch.isclose(u_far[:, 0::2].abs().max(), torch.tensor(p.tau_max, dtype=u.dtype))
    # reset clears the state five calls left: held commands toward another target, the outer
    # step's phase (a new step at the fourth call), and a previous target near enough to read
    # as a moving reference (its velocity below max_ref_rate) if it were kept
    near = TARGET.expand(2, -1) + torch.tensor([0.01, 2e-4] * p.n, dtype=torch.float64)
    for tg in (far, far, far, near, near):
        mpc.act(x, tg)
    mpc.reset(2)
    u2 = mpc.act(x, TARGET.expand(2, -1))
    torch.testing.assert_close(u2, u, rtol=0, atol=1e-9)
    mpc.reset(2)
    a = mpc.act_normalized(x, TARGET.expand(2, -1))
    assert a.shape == (2, 2 * p.n) and a.abs().max() <= 1
    tau, P_cmd = action_to_commands(p, a)
    torch.testing.assert_close(tau, mpc.last_tau, rtol=0, atol=1e-12)
    torch.testing.assert_close(P_cmd, mpc.last_P_cmd, rtol=0, atol=1e-9)
    torch.testing.assert_close(tau, u[:, 0::2], rtol=0, atol=1e-9)


@pytest.mark.parametrize("terminal", ["Q", "dare"])
def test_inactive_constraints_equal_unconstrained_lq(terminal):
    p, H = P3, 25
    # the plain linear MPC of the paper (no affine linearization-error term: that term is
    # second order in the deviation and moves the first input by ~1e-3 relative here)
    mpc = TwoTimescaleMPC(p, horizon=H, terminal=terminal, affine_correction=False)
    mpc.reset(1)
    dq = torch.tensor([[2e-3, 1e-5, -1e-3, -2e-5, 1.5e-3, 1e-5]], dtype=torch.float64)
    dqd = torch.tensor([[1e-3, 1e-5, 0.0, 0.0, -2e-3, -1e-5]], dtype=torch.float64)
    x = _state_at(p, TARGET, dq, dqd)
    mpc.act(x, TARGET)
    # independent reference: linearize, discretize, Riccati (SI units, pressure in Pa)
    A, B, xs, us = linearize_slow(p, TARGET[0])
    Ad, Bd = (m.numpy() for m in discretize(A, B, 0.020))
    Q = np.diag([5e4, 500.0, 1e5, 100.0] * p.n)
    R = np.diag([500.0, 1e-4] * p.n)
    Qf = Q if terminal == "Q" else sla.solve_discrete_are(Ad, Bd, Q, R)
    K0 = _riccati_first_gain(Ad, Bd, Q, R, Qf, H)
    dx0 = (_slow(p, x)[0] - xs).numpy()
    u_lq = us.numpy() - K0 @ dx0
    u_mpc = torch.stack([mpc.last_tau[0], mpc.last_P_cmd[0]], -1).flatten().numpy()
    du_lq, du_mpc = u_lq - us.numpy(), u_mpc - us.numpy()
    assert np.abs(du_lq).max() > 1e-3  # the deviation is not trivially zero
    scale = np.abs(du_lq).reshape(p.n, 2).max(0)  # per input kind (torque, pressure)
    err = np.abs(du_mpc - du_lq).reshape(p.n, 2) / scale
    assert err.max() < 1e-4, (du_mpc, du_lq)
    # constraints really were inactive
    x_pred, u_pred = mpc.predicted(0)
    assert np.all(u_pred[:, 1::2] > 0) and np.all(u_pred[:, 1::2] < p.P_max)
    assert mpc.n_failures == 0 and mpc.n_solves == 1


def _check_solution(mpc, p, tol=1e-6):
    x_pred, u_pred = mpc.predicted(0)
    th, L = x_pred[:, 0::4], x_pred[:, 2::4]
    tau, P = u_pred[:, 0::2], u_pred[:, 1::2]
    assert np.all(np.abs(tau) <= p.tau_max + tol)
    assert np.all(P >= -tol * p.P_max) and np.all(P <= p.P_max * (1 + tol))
    assert np.all(L >= p.L_min - tol) and np.all(L <= p.L_max + tol)
    for i in range(p.n):
        t = touching_angle(p, i)
        if not math.isinf(t):
            assert np.all(np.abs(th[:, i]) <= t - 0.10 + tol)
    lt, lp = mpc.last_tau.numpy(), mpc.last_P_cmd.numpy()
    assert np.all(np.abs(lt) <= p.tau_max) and np.all((lp >= 0) & (lp <= p.P_max))
    return x_pred


def test_honours_boxes_and_collision_on_random_references():
    """Random references near the collision limit and the length box, starting near them with
    velocities toward the bounds (and some references beyond them), so the boxes bind.

    The extension box is narrowed to [58, 70] mm: on the nominal [54, 79] mm box the crease
    spring and the pressure box keep the bellows inside it on their own (holding L_max needs
    about 120 kPa > P_max), so the length bound would never bind."""
    p = presets(3, L_min=0.058, L_max=0.070)
    g = torch.Generator().manual_seed(3)
    lim = touching_angle(p, 1) - 0.10
    mpc = TwoTimescaleMPC(p)
    active_pitch = active_L = 0
    for trial in range(6):
        sgn = 1.0 if trial % 2 == 0 else -1.0
        j = trial % p.n  # the bellows pushed toward its bound
        up = trial < 3
        th = (torch.rand(p.n, generator=g, dtype=torch.float64) - 0.5) * 1.0
        th[1] = sgn * (lim - 0.03)
        L = p.L_min + 0.003 + torch.rand(p.n, generator=g, dtype=torch.float64) * (p.L_max - p.L_min - 0.006)
        L[j] = p.L_max - 0.0003 if up else p.L_min + 0.0003
        q_start = torch.stack([th, L], -1).reshape(1, -1)
        tgt = q_start.clone()
        if trial >= 4:  # references beyond the collision limit and the box
            tgt[0, 2] = sgn * (lim + 0.1)
            tgt[0, 2 * j + 1] = p.L_min - 0.003
        dqd = torch.zeros(1, p.nq, dtype=torch.float64)
        dqd[0, 2] = sgn * 1.0
        dqd[0, 2 * j + 1] = 0.1 if up else -0.1
        x = _state_at(p, q_start, dqd=dqd)
        mpc.reset(1)
        for k in range(9):  # three outer solves, plant stepped in between
            u = mpc.act(x, tgt)
            if k % 4 == 0:
                assert mpc.last_solutions[0].ok, (trial, k, mpc.last_solutions[0].status)
                xp = _check_solution(mpc, p)
                active_pitch += int(np.abs(xp[:, 4]).max() > lim - 1e-4)
                Lp = xp[:, 2::4]
                active_L += int(((Lp > p.L_max - 1e-6) | (Lp < p.L_min + 1e-6)).any())
            x = step(p, x, u)
    assert active_pitch >= 3 and active_L >= 3  # the bounds really bound
    assert mpc.n_failures == 0 and mpc.relinearizations >= 6


def test_closed_loop_regulates_without_collision():
    p = P3
    mpc = TwoTimescaleMPC(p)
    mpc.reset(1)
    x = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    colliding = 0
    for _ in range(240):
        u = mpc.act(x, TARGET)
        x = step(p, x, u)
        q = x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
        adj, non = collision_report(p, q)
        colliding += int((adj | non).sum())
    q = x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
    err = (q - TARGET).abs()[0]
    assert colliding == 0
    assert mpc.n_failures == 0 and mpc.n_solves == 60
    assert err[0::2].max() < 0.01 and err[1::2].max() < 5e-4, err


def test_infeasible_qp_is_reported_and_previous_command_held():
    p = P3
    mpc = TwoTimescaleMPC(p)
    mpc.reset(1)
    x = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    for _ in range(4):
        x = step(p, x, mpc.act(x, TARGET))
    tau_prev, P_prev = mpc.last_tau.clone(), mpc.last_P_cmd.clone()

    def contradictory(env, qp):
        def hook(x_l, x_u):
            # predicted theta_1 one outer step ahead >= 100 rad beyond the reference: unreachable
            x_l[qp.nu] = 100.0
        qp.bounds_hook = hook

    mpc.qp_hook = contradictory
    for _ in range(4):
        u = mpc.act(x, TARGET)
        x = step(p, x, u)
    assert mpc.n_failures == 1 and mpc.n_solves == 2
    assert not mpc.last_solutions[0].ok and "INFEASIBLE" in mpc.last_solutions[0].status.upper()
    assert torch.equal(mpc.last_tau, tau_prev) and torch.equal(mpc.last_P_cmd, P_prev)
    assert torch.equal(u[:, 0::2], tau_prev)
    assert mpc.failure_log == [(4, 0, mpc.last_solutions[0].status)]
    # inverted bounds are also reported, not raised
    mpc.qp_hook = lambda env, qp: setattr(qp, "bounds_hook", lambda xl, xu: xu.__setitem__(0, xl[0] - 1))
    for _ in range(4):
        x = step(p, x, mpc.act(x, TARGET))
    assert mpc.n_failures == 2
    # removing the hook recovers
    mpc.qp_hook = lambda env, qp: setattr(qp, "bounds_hook", None)
    for _ in range(4):
        x = step(p, x, mpc.act(x, TARGET))
    assert mpc.n_failures == 2 and mpc.last_solutions[0].ok


def test_cached_and_rebuilt_backends_agree():
    p = P3
    rec = []
    mpc = TwoTimescaleMPC(p)
    mpc.record = rec
    mpc.reset(1)
    tgt = TARGET.clone()
    tgt[0, 2] = touching_angle(p, 1)  # binding collision constraint
    x = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    for _ in range(9):
        x = step(p, x, mpc.act(x, tgt))
    assert len(rec) == 3
    for e in rec:
        qp = e["qp"]
        # fallback mode: the hard QP on the hot path, its soft twin (lengths + pitch angles) idle
        assert qp.ns == 0 and qp.soft_twin.ns == p.n + int(np.isfinite(mpc.theta_limit).sum())
        assert qp.soft_twin._solver is None
        reb = qp.like(backend="qpsolvers", qp_solver="piqp", kkt_solver="sparse_ldlt")
        sr = reb.solve(e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], d_aff=e["d_aff"])
        sc = e["sol"]
        assert sr.ok and sc.ok
        du_scale = np.abs(sc.du).max(0) + 1e-9
        assert np.all(np.abs(sr.du - sc.du) <= 1e-5 * du_scale + 1e-9)
        assert np.all(np.abs(sr.dx - sc.dx) <= 1e-6 * np.abs(sc.dx).max(0) + 1e-9)
    # the rebuilt backend drives the controller to the same first command
    m2 = TwoTimescaleMPC(p, backend="qpsolvers")
    m2.reset(1)
    x0 = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    m2.act(x0, tgt)
    du_c = rec[0]["sol"].du[0]
    du_r = m2.last_solutions[0].du[0]
    assert np.allclose(du_r, du_c, rtol=1e-5, atol=1e-6)


def test_batched_envs_match_single_env_and_action_inverse():
    p = P3
    tg = torch.cat([TARGET, torch.tensor([[-0.3, 0.07, -0.4, 0.058, 0.2, 0.063]],
                                          dtype=torch.float64)])
    x0 = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n] * 2, dtype=torch.float64))
    mb = TwoTimescaleMPC(p)
    mb.reset(2)
    ub = mb.act(x0, tg)
    ab = mb.act_normalized(x0, tg)
    singles = []
    for i in range(2):
        m = TwoTimescaleMPC(p)
        m.reset(1)
        singles.append(m.act(x0[i:i + 1], tg[i:i + 1]))
    assert torch.allclose(ub, torch.cat(singles), rtol=1e-7, atol=1e-10)
    assert mb.solves.tolist() == [1, 1] and mb.failures.tolist() == [0, 0]
    tau, P = action_to_commands(p, ab)
    assert torch.allclose(tau, mb.last_tau, atol=1e-12) and torch.allclose(P, mb.last_P_cmd, atol=1e-9)
    # a changed target rebuilds only that env's solver
    n_lin = mb.relinearizations
    tg2 = tg.clone()
    tg2[1, 0] += 0.2
    mb.reset(2)
    mb.act(x0, tg2)
    assert mb.relinearizations == n_lin + 1


def test_argument_errors():
    with pytest.raises(ValueError, match="backend"):
        TwoTimescaleMPC(P3, backend="cvxpy")
    with pytest.raises(ValueError, match="multiple"):
        TwoTimescaleMPC(P3, Ts=0.012)
    m = TwoTimescaleMPC(P3)
    m.reset(1)
    with pytest.raises(ValueError, match="target"):
        m.act(torch.zeros(1, P3.nx, dtype=torch.float64), torch.zeros(1, 4, dtype=torch.float64))


@pytest.mark.parametrize("script,args", [
    ("scripts/bench_mpc.py", ["arm=n2", "solves=12", "episode_steps=24"]),
    ("scripts/bench_mpc.py", ["arm=n2", "solves=12", "episode_steps=24", "plant=torch"]),
    ("scripts/experiments/rq5_mpc_cost.py", ["quick=true"]),
])
def test_scripts_run_end_to_end(script, args, tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / script), *args, f"out={tmp_path}"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if "rows" in res:
        assert [r["n"] for r in res["rows"]] == [1, 2] and all(r["solves"] > 0 for r in res["rows"])
    else:
        assert res["cached"]["n"] > 0 and res["rebuilt"]["n"] == res["cached"]["n"]
        assert res["failures"] == 0 and res["cached_rebuilt_max_rel_diff_du0"] < 1e-4
        assert res["plant"] == ("torch" if "plant=torch" in args else "scalar")
        assert res["controller_path"] == "numpy/float batch-1 path"


def test_reference_preview_tracks_a_ramp_tighter():
    """On a ramp the previewed reference (linear-term update) tracks much tighter than
    regulating to the current sample, and a constant goal leaves the linear term zero."""
    p = P3
    T = 40
    q0 = torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64)
    ramp = q0 + torch.linspace(0, 1, T, dtype=torch.float64)[:, None] * torch.tensor(
        [[0.3, 0.0, 0.2, 0.002, -0.2, 0.0]], dtype=torch.float64)
    errs = {}
    for preview in (True, False):
        mpc = TwoTimescaleMPC(p, reference_preview=preview, relin_tol=(1.0, 0.01))
        mpc.reset(1)
        x = _state_at(p, q0)
        e = []
        for k in range(T):
            x = step(p, x, mpc.act(x, ramp[k:k + 1]))
            q = x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
            e.append((q - ramp[k:k + 1])[0, 0::2].abs().max().item())
        errs[preview] = float(np.sqrt(np.mean(np.square(e[T // 2:]))))
        assert mpc.n_failures == 0
    assert errs[True] < 0.3 * errs[False], errs
    mpc = TwoTimescaleMPC(p)
    mpc.reset(1)
    for _ in range(5):
        mpc.act(_state_at(p, TARGET), TARGET)
    qp = mpc._qps[0]
    assert not np.any(qp.c.reshape(qp.H, qp.nb)[:, : qp.nu + qp.nx])  # only the slacks' rho
    assert np.all(qp.c.reshape(qp.H, qp.nb)[:, qp.nu + qp.nx:] > 0)


# ---------------------------------------------------------------------------------------------
# soft state boxes (exact penalty) and the affine linearization-error term

def test_far_goal_from_home_solves_and_is_reached_without_collision():
    """Home (L = 60 mm) toward a goal with a bellows at 77 mm, where the Kresling crease is much
    stiffer than at home: the QP about the goal used to be primal infeasible on the first solve
    and the held command drove the arm into a collision."""
    p = presets(2)
    x, _ = equilibrium_state(p, torch.tensor([[0, p.L_rest, 0, p.L_rest]], dtype=torch.float64))
    tgt = torch.tensor([[1.9173, 0.077, -0.0751, 0.0657]], dtype=torch.float64)
    m = TwoTimescaleMPC(p)
    m.reset(1)
    m.act(x, tgt)
    assert m.last_solutions[0].ok and m.last_solutions[0].status == "solved"
    m.reset(1)
    colliding, err_late = 0, []
    for k in range(400):
        x = step(p, x, m.act(x, tgt))
        q = x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
        adj, non = collision_report(p, q)
        colliding += int((adj | non).sum())
        if k >= 300:
            err_late.append((q - tgt).abs()[0])
    err = torch.stack(err_late).max(0).values  # held over the last 100 steps
    assert colliding == 0 and m.n_failures == 0
    assert err[0::2].max() < 0.01 and err[1::2].max() < 5e-4, err


def _box_case_records():
    """Closed-loop solves where the collision and length boxes bind but are feasible (the
    narrowed-box scenario of test_honours_boxes_and_collision_on_random_references)."""
    p = presets(3, L_min=0.058, L_max=0.070)
    lim = touching_angle(p, 1) - 0.10
    rec = []
    mpc = TwoTimescaleMPC(p, soft_state="off")
    for sgn, up in ((1.0, True), (-1.0, False)):
        q_start = torch.tensor([[0.2, 0.064, sgn * (lim - 0.005), 0.064, -0.1,
                                 p.L_max - 0.0003 if up else p.L_min + 0.0003]], dtype=torch.float64)
        dqd = torch.zeros(1, p.nq, dtype=torch.float64)
        dqd[0, 2], dqd[0, 5] = sgn * 2.0, 0.3 if up else -0.3
        x = _state_at(p, q_start, dqd=dqd)
        mpc.reset(1)
        mpc.record = rec
        for _ in range(9):
            x = step(p, x, mpc.act(x, q_start))
    return p, mpc, rec


def test_soft_qp_equals_hard_qp_when_feasible():
    p, mpc, rec = _box_case_records()
    active = 0
    idx, rho, mu = (v for v in TwoTimescaleMPC(p)._soft_kwargs().values())
    for e in rec:
        hard = e["sol"]
        assert hard.ok and hard.slack.size == 0
        soft_qp = e["qp"].like(soft_idx=idx, soft_linear=rho, soft_quadratic=mu)
        assert soft_qp.G is not None and soft_qp.nb == soft_qp.nu + soft_qp.nx + len(idx)
        soft = soft_qp.solve(e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], d_aff=e["d_aff"])
        assert soft.ok and soft.slack.shape == (soft_qp.H, len(idx))
        assert soft.slack.max() < 1e-7
        scale = np.abs(hard.du).max(0) + 1e-9
        assert np.all(np.abs(soft.du - hard.du) <= 1e-4 * scale), np.abs(soft.du - hard.du).max(0)
        assert np.abs(soft.dx - hard.dx).max() < 1e-6
        x_pred = e["sol"].extra["x_star"] + hard.dx
        active += int(np.abs(x_pred[:, 4]).max() > touching_angle(p, 1) - 0.10 - 1e-5
                      or (x_pred[:, 2::4] > p.L_max - 1e-6).any()
                      or (x_pred[:, 2::4] < p.L_min + 1e-6).any())
    assert active >= 2  # the boxes really bound
    # the rebuilt (qpsolvers) path of the soft problem agrees as well
    e = rec[0]
    reb = e["qp"].like(soft_idx=idx, soft_linear=rho, soft_quadratic=mu, backend="qpsolvers",
                       kkt_solver="sparse_ldlt")
    sr = reb.solve(e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], d_aff=e["d_aff"])
    assert sr.ok and np.abs(sr.du - e["sol"].du).max(0).max() <= 1e-4 * np.abs(e["sol"].du).max()


@pytest.mark.parametrize("mode", ["fallback", "always"])
def test_start_outside_the_collision_box_is_relaxed_and_reported(mode):
    """The pitch joint 0.15 rad beyond its collision bound (touching angle - 0.10 rad) and still
    turning outward at 5 rad/s: no torque within the box brings the predicted state back inside
    the box one outer step later, so the hard QP is infeasible; the soft one solves and reports
    the relaxation (a relaxed solve is not a failure).  (Start states beyond the length box
    are not enough: the axial dynamics are fast enough to recover within one outer step.)"""
    p = P3
    lim = touching_angle(p, 1) - 0.10
    q = torch.tensor([[0.2, 0.064, lim + 0.15, 0.064, -0.1, 0.064]], dtype=torch.float64)
    dqd = torch.zeros(1, p.nq, dtype=torch.float64)
    dqd[0, 2] = 5.0
    x = _state_at(p, q, dqd=dqd)
    tgt = q.clone()
    tgt[0, 2] = lim - 0.2
    hard = TwoTimescaleMPC(p, soft_state="off")
    hard.reset(1)
    hard.act(x, tgt)
    assert hard.n_failures == 1 and "INFEASIBLE" in hard.last_solutions[0].status.upper()
    m = TwoTimescaleMPC(p, soft_state=mode)
    m.reset(1)
    m.act(x, tgt)
    sol = m.last_solutions[0]
    assert sol.ok and m.n_failures == 0
    assert m.slack_active.tolist() == [1] and m.n_slack_active == 1
    assert sol.extra["relaxed"] and m.slack_log[0][:2] == (0, 0)
    viol = m.max_violation
    assert viol["theta_rad"] > 0.01 and viol["theta_rad"] == pytest.approx(m.max_violation_theta[0])
    assert max(viol.values()) == pytest.approx(sol.slack.max(), rel=1e-9)
    x_pred, _ = m.predicted(0)
    assert x_pred[0, 4] > lim + 0.01  # the first predicted pitch angle is really outside the box
    if mode == "fallback":
        assert m.fallbacks.tolist() == [1] and "INFEASIBLE" in sol.extra["hard_status"].upper()
    # the commands stay in their hard boxes
    assert np.all((m.last_P_cmd.numpy() >= 0) & (m.last_P_cmd.numpy() <= p.P_max))
    assert np.all(np.abs(m.last_tau.numpy()) <= p.tau_max)


def _recorded_solves(steps: int) -> list:
    """The MPC's solve records (``TwoTimescaleMPC.record``) of ``steps`` steps from home toward
    TARGET at N = 3."""
    p = P3
    rec = []
    mpc = TwoTimescaleMPC(p)
    mpc.record = rec
    mpc.reset(1)
    x = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    for _ in range(steps):
        x = step(p, x, mpc.act(x, TARGET))
    return rec


def test_partial_update_equals_full_update_and_fresh_setup():
    """The hot path hands update() only what changed (b every solve; the bounds only when a box
    moved): the same solutions as passing every array, and as a solver set up afresh."""
    rec = _recorded_solves(24)
    assert len(rec) == 6 and len({id(e["qp"]) for e in rec}) == 1
    full = rec[0]["qp"].like()
    for k, e in enumerate(rec):
        args = (e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], e["x_ref"], e["d_aff"])
        full._bounds_changed = True  # force x_l, x_u into update()
        sf = full.solve(*args)
        fresh = e["qp"].like().solve(*args)  # setup() with every array
        sc = e["sol"]
        assert sc.ok and sf.ok and fresh.ok
        scale = np.abs(sc.du).max(0) + 1e-9
        assert np.all(np.abs(sf.du - sc.du) <= 1e-9 * scale + 1e-12)
        assert np.all(np.abs(fresh.du - sc.du) <= 1e-7 * scale + 1e-12)
    # the boxes moved (a new feedforward): the bounds are passed again and honoured
    qp = rec[0]["qp"]
    e = rec[-1]
    u_hi = e["u_hi"].copy()
    u_hi[1::2] = np.minimum(u_hi[1::2], 0.0)  # no pressure above the feedforward
    s = qp.solve(e["dx0"], e["u_lo"], u_hi, e["x_lo"], e["x_hi"], None, e["d_aff"])
    assert s.ok and np.all(s.du[:, 1::2] <= 1e-6)


def test_duality_gap_tolerance_keeps_the_solution_and_saves_iterations():
    """The controller's eps_duality_gap_abs = 1e-6 (issue 22) against PIQP's 1e-8 on the same
    closed-loop problems: the first inputs agree to round-off level of the command (far below a
    float32 action's resolution), with fewer interior-point iterations once near the target."""
    from hybridrl.teachers.mpc import DEFAULT_SOLVER_SETTINGS

    assert DEFAULT_SOLVER_SETTINGS["eps_duality_gap_abs"] == 1e-6
    tight = {**DEFAULT_SOLVER_SETTINGS, "eps_duality_gap_abs": 1e-8}
    rec = [e for e in _recorded_solves(240) if not e["sol"].extra["setup"]]
    qps, it_new, it_old, d_tau, d_p = {}, 0, 0, 0.0, 0.0
    for e in rec:
        args = (e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], e["x_ref"], e["d_aff"])
        qp = qps.setdefault(id(e["qp"]), e["qp"].like(solver_settings=tight))
        s_old, s_new = qp.solve(*args), e["sol"]
        assert s_old.ok and s_new.ok
        it_new, it_old = it_new + s_new.iterations, it_old + s_old.iterations
        d_tau = max(d_tau, float(np.abs(s_new.du[0, 0::2] - s_old.du[0, 0::2]).max()))
        d_p = max(d_p, float(np.abs(s_new.du[0, 1::2] - s_old.du[0, 1::2]).max()))
    assert len(rec) >= 50
    assert d_tau <= 1e-7 and d_p <= 1e-3, (d_tau, d_p)  # N m, Pa
    assert it_new < it_old, (it_new, it_old)


def test_affine_terms_float_and_batched_paths_agree():
    """The affine correction on Python floats (few channels) and on one batched torch call."""
    from hybridrl.teachers import mpc as mpc_mod

    p = P3
    mpc = TwoTimescaleMPC(p)
    mpc.reset(1)
    x = _state_at(p, torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64))
    mpc.act(x, TARGET)
    qp = mpc._qps[0]
    rng = np.random.default_rng(0)
    B = 12
    xs = np.tile(_slow(p, x).numpy(), (B, 1))
    xs[:, 2::4] += rng.uniform(-0.012, 0.012, (B, p.n))  # some lengths beyond the box
    dx0 = xs - np.tile(mpc.last_solutions[0].extra["x_star"], (B, 1))
    batched = mpc._affine_terms([qp] * B, xs, dx0)
    assert xs[:, 2::4].size > mpc_mod._FLOAT_EVALS  # the torch path
    singles = np.stack([mpc._affine_term(qp, xs[i], dx0[i]) for i in range(B)])  # floats
    assert np.abs(batched).max() > 0
    np.testing.assert_allclose(singles, batched, rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# the batch-1 path (numpy and floats) and the hot path's box check

@pytest.mark.parametrize("loop", ["modeled", "naive_pi"])
def test_batch1_float_path_equals_torch_path(loop):
    """One float64 CPU arm takes ``_act_one`` (numpy/floats, no torch op per step); it gives the
    torch path's inputs, commands and QP data, on a moving reference with preview (reference
    velocity, box projection, relinearization) and with a stateful pressure loop; the paths
    may alternate on one controller."""
    from hybridrl.teachers.pressure import make_pressure_loop

    p = P3
    T = 48
    q0 = torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64)
    ramp = q0 + torch.linspace(0, 1, T, dtype=torch.float64)[:, None] * torch.tensor(
        [[0.3, 0.0, 0.2, 0.03, -0.2, 0.0]], dtype=torch.float64)  # L_2 ramps beyond L_max
    runs = {}
    for mode in ("fast", "torch", "alternate"):
        mpc = TwoTimescaleMPC(p, reference_preview=True, pressure_loop=make_pressure_loop(loop))
        mpc.record = rec = []
        mpc.reset(1)
        x = _state_at(p, q0)
        us = []
        for k in range(T):
            mpc.fast = mode == "fast" or (mode == "alternate" and (k // 3) % 2 == 0)
            tgt = ramp[k:k + 1]
            assert mpc._float_step(x, tgt) == mpc.fast
            u = mpc.act(x, tgt)
            assert u.shape == (1, p.nq) and u.dtype == torch.float64
            us.append(u)
            x = step(p, x, u)
        assert mpc.relinearizations >= 2 and mpc.n_failures == 0
        runs[mode] = (torch.cat(us), rec, mpc)
    u_t, rec_t, m_t = runs["torch"]
    scale = u_t.abs().amax(0) + 1e-12
    for mode in ("fast", "alternate"):
        u_f, rec_f, m_f = runs[mode]
        assert float(((u_f - u_t).abs() / scale).max()) <= 1e-12
        assert len(rec_f) == len(rec_t)
        for a, b in zip(rec_f, rec_t):
            for k in ("dx0", "u_lo", "u_hi", "x_lo", "x_hi", "x_ref", "d_aff"):
                if a[k] is None:
                    assert b[k] is None
                else:
                    np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-15)
        torch.testing.assert_close(m_f.last_tau, m_t.last_tau, rtol=1e-12, atol=0)
        torch.testing.assert_close(m_f.last_P_cmd, m_t.last_P_cmd, rtol=1e-12, atol=0)


def test_batch1_path_is_not_taken_where_it_does_not_apply():
    """Batches, float32, autograd, an estimator or an observer, ``fast=False``: the torch path."""
    from hybridrl.teachers.estimator import DisturbanceEstimator

    p = P3
    x = _state_at(p, TARGET)
    m = TwoTimescaleMPC(p)
    m.reset(1)
    assert m._float_step(x, TARGET)
    assert not m._float_step(x.float(), TARGET)
    assert not m._float_step(x.clone().requires_grad_(True), TARGET)
    m.fast = False
    assert not m._float_step(x, TARGET)
    m2 = TwoTimescaleMPC(p, estimator=DisturbanceEstimator(p))
    m2.reset(1)
    assert not m2._float_step(x, TARGET)
    m3 = TwoTimescaleMPC(p)
    m3.reset(2)
    assert not m3._float_step(x.repeat(2, 1), TARGET.repeat(2, 1))
    # a float32 target on a float64 state takes the batch-1 path and equals the torch path
    m4, m5 = TwoTimescaleMPC(p), TwoTimescaleMPC(p)
    m5.fast = False
    for m_ in (m4, m5):
        m_.reset(1)
    t32 = TARGET.float()
    for _ in range(5):
        ua, ub = m4.act(x, t32), m5.act(x, t32)
        torch.testing.assert_close(ua, ub, rtol=1e-12, atol=0)


def test_box_check_rewrites_bounds_only_when_a_box_changed():
    """set_data compares the boxes' bytes: equal boxes (new arrays, same values) leave the
    bounds alone; changed, strided or list boxes are rewritten, and every
    variant gives the solution of a fresh setup on the same data."""
    e = _recorded_solves(8)[-1]
    qp = e["qp"]
    base = (e["dx0"], e["u_lo"], e["u_hi"], e["x_lo"], e["x_hi"], None, e["d_aff"])
    ref = qp.like().solve(*base)
    qp.solve(*base)
    copies = tuple(a.copy() if isinstance(a, np.ndarray) else a for a in base)
    qp.set_data(*copies)
    assert not qp._bounds_changed  # same values in new arrays: nothing to hand to update()
    sol = qp.solve(*copies)
    np.testing.assert_allclose(sol.du, ref.du, rtol=0, atol=1e-9 * np.abs(ref.du).max())
    nc = np.repeat(e["u_lo"], 2)[::2]  # a strided view with the same values
    assert not nc.flags.c_contiguous
    for name, u_lo in (("strided", nc), ("list", list(e["u_lo"]))):
        qp.set_data(*base)
        qp.set_data(base[0], u_lo, *base[2:])
        assert qp._bounds_changed, name  # not keyed: rewritten every time
        sol = qp.solve(base[0], u_lo, *base[2:])
        np.testing.assert_allclose(sol.du, ref.du, rtol=0, atol=1e-9 * np.abs(ref.du).max())
    # a changed box is rewritten and honoured, then the old one again
    u_hi = e["u_hi"].copy()
    u_hi[1::2] = np.minimum(u_hi[1::2], 0.0)
    s = qp.solve(e["dx0"], e["u_lo"], u_hi, e["x_lo"], e["x_hi"], None, e["d_aff"])
    assert s.ok and np.all(s.du[:, 1::2] <= 1e-6)
    sol = qp.solve(*base)
    assert not qp._bounds_changed
    np.testing.assert_allclose(sol.du, ref.du, rtol=0, atol=1e-9 * np.abs(ref.du).max())


def test_inertia_scaling_removes_the_base_yaw_limit_cycle():
    """N = 2, home toward a strongly bent goal behind a base-yaw swing (a raw goal of seed 1000,
    issue 21): the QP's model at the goal has a base-yaw inertia M_11 ten times the upright
    arm's, so the paper's MPC (inertia_scaling=False) drives the light upright yaw ten times
    harder than it predicts and enters a bang-bang limit cycle at +-tau_max (|yaw rate| ~ 70
    rad/s, the pitch never bends); with the torque deviations scaled by M_jj(q) / M_jj(q_lin)
    the arm reaches the goal."""
    from hybridrl.plant.dynamics import mass_matrix

    p = presets(2)
    home = torch.tensor([[0, p.L_rest, 0, p.L_rest]], dtype=torch.float64)
    tgt = torch.tensor([[-1.138, 0.070, -1.634, 0.077]], dtype=torch.float64)
    assert mass_matrix(p, tgt[0])[0, 0] > 8 * mass_matrix(p, home[0])[0, 0]
    peak, err = {}, {}
    for scaled in (False, True):
        x, _ = equilibrium_state(p, home)
        m = TwoTimescaleMPC(p, inertia_scaling=scaled)
        m.reset(1)
        rate = []
        for _ in range(200):
            x = step(p, x, m.act(x, tgt))
            rate.append(abs(float(x[0, 1])))
        q = x.unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
        peak[scaled], err[scaled] = max(rate[100:]), float((q - tgt).abs().max())
        assert m.n_failures == 0
    assert peak[False] > 30 and err[False] > 0.5, (peak, err)  # the limit cycle
    assert peak[True] < 0.5 and err[True] < 0.01, (peak, err)


def test_inertia_scaling_scales_the_joint_torque_deviation_only():
    """u_0 = u_ff + S du_0 with S = diag(M_jj(q) / M_jj(q_lin)) on the joint rows: at the
    linearization posture the command is the paper's, elsewhere the joint torques' deviation from
    the feedforward is scaled by the inertia ratio and the pressures are unchanged."""
    from hybridrl.plant.dynamics import mass_matrix

    p = presets(2)
    tgt = torch.tensor([[0.6, 0.070, -1.2, 0.074]], dtype=torch.float64)
    for q0, same in ((tgt, True), (torch.tensor([[0.1, 0.064, -0.3, 0.066]],
                                                dtype=torch.float64), False)):
        x, _ = equilibrium_state(p, q0)
        plain, scaled = TwoTimescaleMPC(p), TwoTimescaleMPC(p, inertia_scaling=True)
        for m in (plain, scaled):
            m.reset(1)
            m.act(x, tgt)
        sol = plain.last_solutions[0]
        u_ff, du = sol.extra["u_ff"], sol.du[0]
        s = (mass_matrix(p, q0[0]).diagonal()[0::2] / mass_matrix(p, tgt[0]).diagonal()[0::2]
             ).numpy()
        np.testing.assert_allclose(scaled.last_solutions[0].extra["inertia_scale"], s, rtol=1e-12)
        tau = np.clip(u_ff[0::2] + s * du[0::2], -p.tau_max, p.tau_max)
        np.testing.assert_allclose(scaled.last_tau[0].numpy(), tau, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(scaled.last_P_cmd.numpy(), plain.last_P_cmd.numpy(), rtol=1e-9)
        assert np.allclose(s, 1.0) == same
        if not same:
            assert not np.allclose(scaled.last_tau.numpy(), plain.last_tau.numpy())
