"""Static equilibria, linearizations and discretization (hybridrl.plant.linearize)."""

import numpy as np
import pytest
import scipy.linalg
import torch

from hybridrl.plant import derivative, presets
from hybridrl.plant.calibration import sample_configurations
from hybridrl.plant.dynamics import join_state, split_state
from hybridrl.plant.linearize import (discretize, equilibrium_state, holding_inputs,
                                      linearize_full, linearize_slow, slow_derivative,
                                      slow_state_indices)

torch.set_num_threads(1)
DT = torch.float64


def _configs(p, n, seed):
    return sample_configurations(p, n, torch.Generator().manual_seed(seed))


def _fd_jacobian(f, x, eps):
    """Central differences of f at x (1-D), columns = d f / d x_k."""
    cols = []
    for k in range(x.numel()):
        e = torch.zeros_like(x)
        e[k] = eps[k] if torch.is_tensor(eps) else eps
        cols.append((f(x + e) - f(x - e)) / (2 * e[k]))
    return torch.stack(cols, -1)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_equilibrium_is_a_fixed_point(n):
    p = presets(n)
    q = _configs(p, 64, seed=n)
    z = torch.rand(64, n, dtype=DT, generator=torch.Generator().manual_seed(5)) * 2 - 1
    x, u = equilibrium_state(p, q, z)
    f = derivative(p, x, u)
    # accelerations in m/s^2 or rad/s^2; gravity is ~10, round-off ~1e-12
    assert f.abs().max().item() < 1e-9
    qq, qd, P, zz = split_state(p, x)
    assert torch.equal(qq, q) and torch.equal(zz, z) and qd.abs().max() == 0
    tau0, P0 = holding_inputs(p, q, z)
    assert torch.allclose(P, P0)
    assert torch.allclose(u[..., 0::2], tau0) and u[..., 1::2].abs().max() == 0


def _generic_state(p, seed):
    """A state away from the kinks of the model: L' != 0, z in (-1, 1) off 0, P > 0."""
    g = torch.Generator().manual_seed(seed)
    q = _configs(p, 1, seed)[0]
    q[1::2] = q[1::2].clamp(0.058, 0.077)
    qd = (torch.rand(p.nq, dtype=DT, generator=g) - 0.5) * 0.4
    qd[1::2] = torch.where(qd[1::2].abs() < 0.02, torch.full_like(qd[1::2], 0.05), qd[1::2])
    P = 5e3 + 30e3 * torch.rand(p.n, dtype=DT, generator=g)
    z = 0.2 + 0.5 * torch.rand(p.n, dtype=DT, generator=g)
    x = join_state(p, q, qd, P, z)
    u = torch.stack([(torch.rand(p.n, dtype=DT, generator=g) - 0.5) * 2,
                     (torch.rand(p.n, dtype=DT, generator=g) - 0.5) * 4e-3], -1).flatten()
    return x, u


@pytest.mark.parametrize("n,seed", [(1, 0), (2, 1), (3, 2), (3, 3)])
def test_linearize_full_matches_finite_differences(n, seed):
    p = presets(n)
    x, u = _generic_state(p, seed)
    A, B = linearize_full(p, x, u)
    # steps scaled to each state's magnitude (rad, rad/s, m, m/s, Pa, -)
    sx = torch.tensor([1e-6, 1e-5, 1e-7, 1e-6, 1e-1, 1e-6] * n, dtype=DT)
    su = torch.tensor([1e-5, 1e-8] * n, dtype=DT)
    A_fd = _fd_jacobian(lambda a: derivative(p, a, u), x, sx)
    B_fd = _fd_jacobian(lambda b: derivative(p, x, b), u, su)
    scale_A = A_fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    scale_B = B_fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    assert ((A - A_fd).abs() / scale_A).max().item() < 1e-5
    assert ((B - B_fd).abs() / scale_B).max().item() < 1e-5


def test_linearize_full_batched_equals_single():
    p = presets(3)
    xs, us = zip(*[_generic_state(p, s) for s in range(3)])
    X, U = torch.stack(xs), torch.stack(us)
    A, B = linearize_full(p, X, U)
    for k in range(3):
        A1, B1 = linearize_full(p, X[k], U[k])
        # identical up to the round-off of batched linear algebra
        assert torch.allclose(A[k], A1, rtol=1e-10, atol=1e-10 * A1.abs().max().item())
        assert torch.allclose(B[k], B1, rtol=1e-10, atol=1e-10 * B1.abs().max().item())


@pytest.mark.parametrize("n,seed", [(2, 0), (3, 1)])
def test_linearize_slow_matches_finite_differences(n, seed):
    p = presets(n)
    q = _configs(p, 1, seed)[0]
    z = torch.full((n,), 0.3, dtype=DT)
    A, B, xs, us = linearize_slow(p, q, z)
    assert A.shape == (4 * n, 4 * n) and B.shape == (4 * n, 2 * n)
    # it is taken about a rest point of the slow model
    assert slow_derivative(p, xs, us, z).abs().max().item() < 1e-9
    sx = torch.tensor([1e-6, 1e-5, 1e-7, 1e-6] * n, dtype=DT)
    su = torch.tensor([1e-5, 1e-1] * n, dtype=DT)
    A_fd = _fd_jacobian(lambda a: slow_derivative(p, a, us, z), xs, sx)
    B_fd = _fd_jacobian(lambda b: slow_derivative(p, xs, b, z), us, su)
    sA = A_fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    sB = B_fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    assert ((A - A_fd).abs() / sA).max().item() < 1e-5
    assert ((B - B_fd).abs() / sB).max().item() < 1e-5
    # the slow model is the full model's rows [theta, theta', L, L'] with P an input; the
    # autodiff method is exact to round-off, the default central differences to ~1e-8
    A_ad, B_ad, _, _ = linearize_slow(p, q, z, method="autodiff")
    assert ((A - A_ad).abs() / A_ad.abs().amax(-1, keepdim=True).clamp_min(1.0)).max() < 1e-6
    assert ((B - B_ad).abs() / B_ad.abs().amax(-1, keepdim=True).clamp_min(1.0)).max() < 1e-6
    A, B = A_ad, B_ad
    x_full, u_full = equilibrium_state(p, q, z)
    Af, Bf = linearize_full(p, x_full, u_full)
    idx = slow_state_indices(p)
    assert torch.allclose(A, Af[idx][:, idx], rtol=1e-10, atol=1e-10)
    iP = [6 * i + 4 for i in range(n)]
    assert torch.allclose(B[:, 1::2], Af[idx][:, iP], rtol=1e-10, atol=1e-10)
    assert torch.allclose(B[:, 0::2], Bf[idx][:, 0::2], rtol=1e-10, atol=1e-10)


def test_discretize_against_scipy_expm():
    g = np.random.default_rng(0)
    n, m, dt = 5, 2, 0.02
    A = g.normal(size=(n, n)) - 2 * np.eye(n)
    B = g.normal(size=(n, m))
    Ad, Bd = discretize(torch.tensor(A), torch.tensor(B), dt)
    np.testing.assert_allclose(Ad.numpy(), scipy.linalg.expm(A * dt), rtol=1e-12, atol=1e-14)
    # Bd = int_0^dt e^{As} ds B = A^{-1} (e^{A dt} - I) B for invertible A
    Bd_ref = np.linalg.solve(A, (scipy.linalg.expm(A * dt) - np.eye(n)) @ B)
    np.testing.assert_allclose(Bd.numpy(), Bd_ref, rtol=1e-10, atol=1e-13)


def test_discretize_plant_slow_model_and_batch():
    """On the (singular) slow model of the arm: Bd against Simpson quadrature of scipy expm."""
    p = presets(3)
    q = _configs(p, 2, 7)
    As, Bs = zip(*[linearize_slow(p, qq)[:2] for qq in q])
    A, B = torch.stack(As), torch.stack(Bs)
    dt = 0.005
    Ad, Bd = discretize(A, B, dt)
    for k in range(2):
        An, Bn = A[k].numpy(), B[k].numpy()
        np.testing.assert_allclose(Ad[k].numpy(), scipy.linalg.expm(An * dt), rtol=1e-9,
                                   atol=1e-12)
        s = np.linspace(0, dt, 201)
        vals = np.stack([scipy.linalg.expm(An * t) @ Bn for t in s])
        h = s[1] - s[0]
        quad = h / 3 * (vals[0] + vals[-1] + 4 * vals[1:-1:2].sum(0) + 2 * vals[2:-1:2].sum(0))
        np.testing.assert_allclose(Bd[k].numpy(), quad, rtol=1e-7, atol=1e-12 * abs(quad).max())


def test_chamber_is_a_pure_integrator_at_rest():
    """eq. (4): dP'/dP = 0 at L' = 0 (no self-restoring term); -kappa A L' / V otherwise."""
    p = presets(3)
    q = _configs(p, 4, 11)
    g = torch.Generator().manual_seed(2)
    for k in range(4):
        for Ld in (0.0, 0.03):
            qd = torch.zeros(p.nq, dtype=DT)
            qd[1::2] = Ld
            P = 40e3 * torch.rand(p.n, dtype=DT, generator=g) + 1e3
            x = join_state(p, q[k], qd, P, torch.full((p.n,), 0.5, dtype=DT))
            u = torch.zeros(p.nq, dtype=DT)
            u[1::2] = 1e-3
            A, B = linearize_full(p, x, u)
            for i in range(p.n):
                iP = 6 * i + 4
                V = p.V_dead + p.area * q[k, 2 * i + 1].item()
                expect = -p.kappa * p.area * Ld / V
                assert A[iP, iP].item() == pytest.approx(expect, abs=1e-12)
                # dP'/dmdot = kappa RgT / V, dP'/dL' = -kappa (P + P_atm) A / V
                assert B[iP, 2 * i + 1].item() == pytest.approx(p.kappa * p.RgT / V, rel=1e-12)
                assert A[iP, 6 * i + 3].item() == pytest.approx(
                    -p.kappa * (P[i].item() + p.P_atm) * p.area / V, rel=1e-12)
