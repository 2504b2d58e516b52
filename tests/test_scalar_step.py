"""The batch-1 scalar plant step (``hybridrl.plant.scalar``) against the torch step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hybridrl.plant import presets, step
from hybridrl.plant.dynamics import rigid_terms
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.plant.scalar import scalar_step

from test_integrate import _perturbed_states


@pytest.mark.parametrize("n", [1, 2, 3])
def test_scalar_rigid_terms_match_the_torch_ones(n):
    """Body-Jacobian M and Newton-Euler b == rigid_terms (CRBA / RNEA), float64."""
    p = presets(n)
    x, _ = _perturbed_states(p, 4, seed=n)
    q = x.view(4, n, 6)[:, :, [0, 2]].reshape(4, 2 * n)
    qd = x.view(4, n, 6)[:, :, [1, 3]].reshape(4, 2 * n)
    M, b = rigid_terms(p, q, qd)
    ss = scalar_step(p)
    for i in range(4):
        Ms, bs = ss.rigid_terms(q[i].numpy(), qd[i].numpy())
        np.testing.assert_allclose(Ms, M[i].numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(bs, b[i].numpy(), rtol=0, atol=1e-10)


@pytest.mark.parametrize("n", [2, 3])
def test_scalar_step_follows_the_torch_step_through_the_stops(n):
    """30 steps from states driven into both end stops and ordinary ones: the same trajectory
    as the float64 torch step to round-off; torch in gives torch out."""
    p = presets(n)
    x, u = _perturbed_states(p, 6, seed=10 + n)
    x[:2, 3::6] = 2.0  # into L_max, kept inflating
    x[2:4, 3::6] = -2.0  # into L_min
    u[:2, 1::2] = p.mdot_max
    ss = scalar_step(p)
    xt, xs = x.clone(), [x[i].clone() for i in range(6)]
    for _ in range(30):
        xt = step(p, xt, u)
        xs = [ss(xs[i], u[i]) for i in range(6)]
    got = torch.stack(xs)
    assert got.dtype == torch.float64
    scale = torch.tensor([1.0, 1.0, 1e-3, 1e-2, 1e5, 1.0] * n, dtype=torch.float64)
    err = ((got - xt).abs() / scale).max()
    assert err < 1e-9, f"scalar step differs from the torch step by {float(err):.2e} (scaled)"
    assert (got[:2, 2::6] > p.L_max - 2e-4).all()  # held on the upper stop


@pytest.mark.parametrize("n", [1, 2, 3])
def test_scalar_step_matches_the_torch_step_at_many_states(n):
    """One step from 300 states near home (theta = 0, L = L_rest, holding pressures) with noise
    on every component, z in [-0.5, 0.5] and inputs anywhere in (a few beyond) the limits; in
    the last 100 states each bellows is at random on L_min or L_max moving into it, or free.
    The float64 torch step to round-off, component by component."""
    p = presets(n)
    g = torch.Generator().manual_seed(100 + n)
    B, F64 = 300, torch.float64
    q = torch.zeros(p.nq, dtype=F64)
    q[1::2] = p.L_rest
    x0, u0 = equilibrium_state(p, q)
    x, u = x0.repeat(B, 1), u0.repeat(B, 1)
    noise = torch.tensor([1e-2, 1e-2, 1e-3, 1e-2, 1e3, 0.0] * n, dtype=F64)
    x = x + noise * torch.randn(B, p.nx, generator=g, dtype=F64)
    x[:, 5::6] = torch.rand(B, n, generator=g, dtype=F64) - 0.5
    lim = torch.tensor([p.tau_max, p.mdot_max] * n, dtype=F64)
    u = (2 * torch.rand(B, p.nq, generator=g, dtype=F64) - 1) * lim
    u[B - 110:B - 100] *= 3.0  # saturated inputs
    side = torch.randint(0, 3, (100, n), generator=g)
    speed = torch.rand(100, n, generator=g, dtype=F64)
    stop = x[B - 100:]
    for s, L_s, sign in ((0, p.L_max, 1.0), (1, p.L_min, -1.0)):
        on = side == s
        stop[:, 2::6][on] = L_s
        stop[:, 3::6][on] = sign * (stop[:, 3::6][on].abs() + speed[on])
        u[B - 100:, 1::2][on] = sign * p.mdot_max * (0.5 + 0.5 * speed[on])
    ss = scalar_step(p)
    got = torch.stack([ss(x[i], u[i]) for i in range(B)])
    want = step(p, x, u)
    scale = torch.tensor([1.0, 1.0, 1e-3, 1e-2, 1e5, 1.0] * n, dtype=F64)
    err = ((got - want).abs() / scale).view(B, n, 6).amax((0, 1))
    assert (err < 1e-10).all(), f"scaled max |diff| per [th, th', L, L', P, z]: {err.tolist()}"


def test_scalar_step_refuses_batches():
    p = presets(2)
    with pytest.raises(ValueError, match="one arm"):
        scalar_step(p)(np.zeros((2, p.nx)), np.zeros((2, p.nq)))
