"""PID and LQR: closed-form Riccati checks, action map round trip, anti-windup, estimator."""

import math

import numpy as np
import pytest
import torch

from hybridrl.actions import action_to_commands
from hybridrl.plant import presets
from hybridrl.plant.dynamics import split_state
from hybridrl.plant.linearize import equilibrium_state, linearize_slow
from hybridrl.teachers.closedloop import run_closed_loop
from hybridrl.teachers.estimator import DisturbanceEstimator
from hybridrl.teachers.lqr import LQR, dlqr, linearize_slow_fd, segment_block_mask, slow_lqr_gain
from hybridrl.teachers.perturb import perturbed
from hybridrl.teachers.pid import DecoupledPID

P3 = presets(3)
D = torch.float64


def test_dlqr_scalar_closed_form():
    # x+ = a x + b u, cost q x^2 + r u^2: b^2 X^2 + (r - a^2 r - q b^2) X - q r = 0
    for a, b, q, r in [(1.0, 1.0, 1.0, 1.0), (1.2, 0.5, 3.0, 0.7), (0.9, 2.0, 0.1, 5.0)]:
        c1 = r - a * a * r - q * b * b
        X = (-c1 + math.sqrt(c1 * c1 + 4 * b * b * q * r)) / (2 * b * b)
        K, Xs = dlqr(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]]))
        assert Xs[0, 0] == pytest.approx(X, rel=1e-10)
        assert K[0, 0] == pytest.approx(a * b * X / (r + b * b * X), rel=1e-10)
    # a = b = q = r = 1: the golden ratio
    K, X = dlqr(np.eye(1), np.eye(1), np.eye(1), np.eye(1))
    assert X[0, 0] == pytest.approx((1 + math.sqrt(5)) / 2, rel=1e-12)


def test_dlqr_decoupled_double_integrators():
    # two double integrators with different weights: the joint solution is block diagonal and
    # each block equals the single double integrator's solution
    dt = 0.005
    Ad1 = np.array([[1, dt], [0, 1]])
    Bd1 = np.array([[dt * dt / 2], [dt]])
    blocks = [(np.diag([5e4, 500.0]), np.array([[500.0]])), (np.diag([1.0, 0.1]), np.array([[1e-2]]))]
    Ad = np.kron(np.eye(2), Ad1)
    Bd = np.kron(np.eye(2), Bd1)
    Q = np.zeros((4, 4))
    R = np.zeros((2, 2))
    for i, (Qi, Ri) in enumerate(blocks):
        Q[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Qi
        R[i, i] = Ri[0, 0]
    K, X = dlqr(Ad, Bd, Q, R)
    for i, (Qi, Ri) in enumerate(blocks):
        Ki, Xi = dlqr(Ad1, Bd1, Qi, Ri)
        assert np.allclose(K[i, 2 * i:2 * i + 2], Ki[0], rtol=1e-9)
        assert np.allclose(X[2 * i:2 * i + 2, 2 * i:2 * i + 2], Xi, rtol=1e-9)
    assert np.allclose(K[0, 2:], 0) and np.allclose(K[1, :2], 0)
    # the continuous-time limit: position gain -> sqrt(q/r) for a unit-mass double integrator
    Kc, _ = dlqr(np.array([[1, 1e-4], [0, 1]]), np.array([[5e-9], [1e-4]]), np.diag([1e-4, 0.0]),
                 np.array([[1e-4]]))
    assert Kc[0, 0] == pytest.approx(1.0, rel=1e-2)


def test_slow_fd_linearization_matches_jacfwd():
    q = torch.tensor([0.6, 0.066, 0.5, 0.064, -0.5, 0.062], dtype=D)
    A, B, _, _ = linearize_slow(P3, q)
    A2, B2 = linearize_slow_fd(P3, q)
    assert (A - A2).abs().max() <= 1e-6 * A.abs().max()
    assert (B - B2).abs().max() <= 1e-6 * B.abs().max()


def test_decoupled_gain_is_block_diagonal_and_stabilizing():
    q = torch.tensor([0.3, 0.064, 0.5, 0.066, -0.2, 0.062], dtype=D)
    Kd = slow_lqr_gain(P3, q, decoupled=True)
    Kc = slow_lqr_gain(P3, q, decoupled=False)
    mask = segment_block_mask(3, 2, 4)
    assert np.all(Kd[~mask] == 0) and np.abs(Kc[~mask]).max() > 1e-3
    from hybridrl.plant.linearize import discretize
    A, B = linearize_slow_fd(P3, q)
    Ad, Bd = (m.numpy() for m in discretize(A, B, 0.005))
    for K in (Kc, Kd):  # both stabilize the full (coupled) linearization
        assert np.abs(np.linalg.eigvals(Ad - Bd @ K)).max() < 1.0


@pytest.mark.parametrize("make", [lambda p: LQR(p), lambda p: LQR(p, decoupled=True),
                                  lambda p: DecoupledPID(p)])
def test_controller_interface_and_action_roundtrip(make):
    """``Controller`` by behaviour (isinstance on the runtime-checkable Protocol checks only the
    method names): u [B, 2N] float64 within the limits, the torque held in ``last_tau``; a far
    target saturates the torque at tau_max; reset clears integrators, the previous target and
    the inner loop's state, so the same input after it gives the same output; the normalized
    action maps back to the commands."""
    c = make(P3)
    q0 = torch.tensor([[0.0, 0.06] * 3, [0.2, 0.065, 0.3, 0.062, -0.1, 0.064]], dtype=D)
    x, _ = equilibrium_state(P3, q0)
    c.reset(2)
    tgt = torch.tensor([[0.1, 0.062, 0.2, 0.063, -0.1, 0.061]] * 2, dtype=D)
    u = c.act(x, tgt)
    assert u.shape == (2, 6) and u.dtype == D and torch.isfinite(u).all()
    assert (u[:, 0::2].abs() <= P3.tau_max).all() and (u[:, 1::2].abs() <= P3.mdot_max).all()
    assert torch.equal(u[:, 0::2], c.last_tau)
    assert ((c.last_P_cmd >= 0) & (c.last_P_cmd <= P3.P_max)).all()
    far = torch.tensor([[3.0, 0.079, 1.7, 0.079, -3.0, 0.079]] * 2, dtype=D)
    for _ in range(5):  # a target far away (the integrators wind), then one near tgt
        u_far = c.act(x, far)
        assert (u_far[:, 0::2].abs() <= P3.tau_max).all()
    assert u_far[:, 0::2].abs().max() == P3.tau_max  # saturated, clipped to the limit
    c.act(x, tgt + 1e-3)
    c.reset(2)
    torch.testing.assert_close(c.act(x, tgt), u, rtol=0, atol=1e-12)
    c.reset(2)
    a = c.act_normalized(x, tgt)
    assert a.shape == (2, 6) and a.abs().max() <= 1
    tau, P_cmd = action_to_commands(P3, a)
    assert torch.allclose(tau, c.last_tau, atol=1e-12, rtol=0)
    assert torch.allclose(P_cmd, c.last_P_cmd, atol=1e-9, rtol=0)


def test_lqr_holds_equilibrium_and_is_batch_consistent():
    q0 = torch.tensor([[0.0, 0.06] * 3, [0.3, 0.066, 0.5, 0.064, -0.5, 0.062]], dtype=D)
    x0, _ = equilibrium_state(P3, q0)
    out = run_closed_loop(LQR(P3), P3, x0, q0.unsqueeze(0).expand(60, -1, -1), 60)
    q = split_state(P3, out["x"][-1])[0]
    assert (q - q0).abs().max() < 2e-4
    one = run_closed_loop(LQR(P3), P3, x0[1:], q0[1:].unsqueeze(0).expand(60, -1, -1), 60)
    assert torch.allclose(one["x"][:, 0], out["x"][:, 1], atol=1e-10)


def test_pid_antiwindup_bounds_integrators():
    c = DecoupledPID(P3)
    x, _ = equilibrium_state(P3, torch.tensor([[0.0, 0.06] * 3], dtype=D))
    far = torch.tensor([[3.0, 0.079, 1.7, 0.079, -3.0, 0.079]], dtype=D)  # saturates every output
    c.reset(1)
    hist = []
    for _ in range(400):  # plant frozen: the error never shrinks
        c.act(x, far)
        hist.append((c.I_th.clone(), c.I_L.clone()))
    ki = c._g("ki_th", x)
    kiL = c._g("ki_L", x)
    assert torch.all((ki * c.I_th).abs() <= P3.tau_max + 1e-9)
    assert torch.all(kiL * c.I_L <= P3.P_max + 1e-6)
    assert torch.equal(hist[-1][0], hist[-100][0]) and torch.equal(hist[-1][1], hist[-100][1])
    # conditional integration stops the integrator once the output reaches the limit
    assert torch.allclose(c.last_tau.abs(), torch.full_like(c.last_tau, P3.tau_max))
    assert torch.allclose(c.last_P_cmd, torch.full_like(c.last_P_cmd, P3.P_max))
    # and the output reverses at once when the error changes sign (no wound-up integrator)
    back = far.clone()
    back[:, 0::2] = -far[:, 0::2]
    back[:, 1::2] = 0.055
    c.act(x, back)
    assert torch.all(c.last_tau * torch.sign(far[:, 0::2]) < 0)
    assert torch.all(c.last_P_cmd < P3.P_max)


def test_estimator_removes_payload_offset_with_lqr():
    p_plant = perturbed(P3, "payload", 0.25)
    q_d = torch.tensor([[0.0, 0.066, 0.8, 0.066, 0.0, 0.064]], dtype=D)
    x0, _ = equilibrium_state(P3, q_d)
    tg = q_d.unsqueeze(0).expand(300, -1, -1)
    errs = []
    # K_theta = 20 (paper: 5) so that the integrator settles within the short test run
    for est in (False, DisturbanceEstimator(P3, K_theta=20.0)):
        out = run_closed_loop(LQR(P3, estimator=est), p_plant, x0, tg, 300)
        e = (split_state(P3, out["x"][-50:])[0] - q_d).abs().mean(0)[0]
        errs.append(e)
    off, on = errs
    assert off[2] > 0.01  # the payload bends the pitch joint without integral action
    assert on[2] < 0.3 * off[2], (off, on)
    assert on[1::2].max() < 0.5 * off[1::2].max() + 1e-4
