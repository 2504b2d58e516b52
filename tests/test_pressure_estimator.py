"""Inner pressure loops, the disturbance estimator and the feedforward."""

import math

import pytest
import torch

from hybridrl.plant import presets
from hybridrl.plant.chamber import pressure_update
from hybridrl.plant.dynamics import elastic_force, join_state
from hybridrl.plant.linearize import holding_inputs
from hybridrl.teachers.estimator import DisturbanceEstimator
from hybridrl.teachers.feedforward import feedforward
from hybridrl.teachers.pressure import (FeedbackLinearizingLoop, IdealLoop, NaivePILoop,
                                        make_pressure_loop)

P3 = presets(3)
D = torch.float64


def _state(p, L, Ld, P):
    B = L.shape[0]
    q = torch.stack([torch.zeros_like(L), L], -1).flatten(-2)
    qd = torch.stack([torch.zeros_like(L), Ld], -1).flatten(-2)
    return join_state(p, q, qd, P, torch.zeros(B, p.n, dtype=D))


def _chamber_alone(p, loop, L, Ld, P0, P_cmd, T, dt=0.005, sub=50):
    """Simulate eq. (4) alone with a prescribed L(t) = L + Ld t, the loop's flow held per step."""
    P, Ls, out = P0.clone(), L.clone(), []
    loop.reset(L.shape[0])
    for _ in range(T):
        m = loop.flow(p, _state(p, Ls, Ld, P), P_cmd)
        for _ in range(sub):
            L_new = Ls + Ld * dt / sub
            P = pressure_update(p, P, Ls, L_new, m, dt / sub)
            Ls = L_new
        out.append(P)
    return torch.stack(out)


@pytest.mark.parametrize("Ld", [0.0, 0.02])
def test_modeled_loop_converges_at_lambda_P(Ld):
    p = P3
    lam = 50.0
    L = torch.full((2, 3), 0.065, dtype=D)
    P0 = torch.full((2, 3), 10e3, dtype=D)
    P_cmd = torch.full((2, 3), 12e3, dtype=D)  # small step: flow limit inactive
    T = 40
    P = _chamber_alone(p, FeedbackLinearizingLoop(lam), L, torch.full_like(L, Ld), P0, P_cmd, T)
    # zero-order-held feedback linearization is exact in discrete time: e_k = (1 - lam dt)^k e_0
    expected = P_cmd[0, 0] - (P_cmd[0, 0] - P0[0, 0]) * (1 - lam * 0.005) ** torch.arange(1, T + 1)
    err = (P[:, 0, 0] - expected).abs().max().item()
    assert err < 0.03 * 2e3, err
    # held at a fine step the loop is first order at rate lambda_P: e(t) = e_0 exp(-lambda_P t)
    Pf = _chamber_alone(p, FeedbackLinearizingLoop(lam), L, torch.full_like(L, Ld), P0, P_cmd, 40,
                        dt=5e-4, sub=5)
    rate = -math.log((P_cmd[0, 0] - Pf[-1, 0, 0]).item() / 2e3) / 0.02
    assert abs(rate - lam) < 0.03 * lam, rate


def test_naive_pi_reaches_command_and_antiwindup_bounds_integrator():
    p = P3
    loop = NaivePILoop()
    L = torch.full((1, 3), 0.065, dtype=D)
    P = _chamber_alone(p, loop, L, torch.zeros_like(L), torch.zeros_like(L),
                       torch.full_like(L, 20e3), 200)
    assert (P[-1] - 20e3).abs().max() < 50.0
    # a huge demand saturates the valve; the integrator must stay bounded
    loop.reset(1)
    x = _state(p, L, torch.zeros_like(L), torch.zeros_like(L))
    for _ in range(1000):
        m = loop.flow(p, x, torch.full_like(L, 1e9))
    assert torch.all(m == p.mdot_max)
    assert torch.all(loop.ki * loop.I <= p.mdot_max + 1e-15)
    I_sat = loop.I.clone()
    for _ in range(100):
        loop.flow(p, x, torch.full_like(L, 1e9))
    assert torch.equal(loop.I, I_sat)  # frozen while saturated


def test_ideal_loop_and_factory():
    assert IdealLoop.ideal and not NaivePILoop.ideal and not FeedbackLinearizingLoop.ideal
    x = torch.zeros(4, P3.nx, dtype=D)
    assert torch.equal(IdealLoop().flow(P3, x, torch.ones(4, 3, dtype=D)), torch.zeros(4, 3, dtype=D))
    assert isinstance(make_pressure_loop("modeled"), FeedbackLinearizingLoop)
    with pytest.raises(ValueError, match="allowed"):
        make_pressure_loop("magic")


def test_estimator_sign_and_switch():
    est = DisturbanceEstimator(P3, K_theta=5.0, K_L=5000.0)
    est.reset(2)
    q_d = torch.tensor([[0.0, 0.06] * 3] * 2, dtype=D)
    q = q_d.clone()
    q[:, 1] -= 1e-3  # sag on bellows 1
    for _ in range(10):
        d = est.update(q, q_d)
    assert d[0, 1].item() == pytest.approx(-10 * 0.005 * 5000 * 1e-3)
    assert torch.all(d[:, [0, 2, 3, 4, 5]] == 0)
    off = DisturbanceEstimator(P3, enabled=False)
    off.reset(2)
    assert torch.all(off.update(q, q_d) == 0)


def test_feedforward_holds_and_compensates_hysteresis():
    torch.manual_seed(0)
    q = torch.tensor([[0.3, 0.06, -0.5, 0.07, 0.2, 0.058]], dtype=D)
    z = torch.tensor([[0.7, -0.4, 1.0]], dtype=D)
    tau0, P0 = feedforward(P3, q)
    t_ref, P_ref = holding_inputs(P3, q)
    assert torch.allclose(tau0, t_ref) and torch.allclose(P0, P_ref)
    _, P0c = feedforward(P3, q, z, hysteresis_comp=True)
    # the compensation equals the z-part of F_elastic divided by the area
    dF = (elastic_force(P3, q, z) - elastic_force(P3, q, torch.zeros_like(z)))[:, 1::2]
    assert torch.allclose(P0c - P0, dF / P3.area, rtol=1e-10)
    assert (P0c - P0).abs().max() > 1.0
