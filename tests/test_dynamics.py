"""Structural tests of the coupled model (eqs. 1-5): M(q) and C(q, q'), the energy balance, the
adiabatic chamber, Bouc-Wen hysteresis, ``derivative`` vs ``step``, dtype/batch behaviour and
bad input."""

import math

import pytest
import torch

from hybridrl.plant import (ArmParams, coriolis, coriolis_matrix, derivative, energy, gravity,
                            join_state, joint_limits, mass_matrix, presets, split_state, step)
from hybridrl.plant.chamber import volume
from hybridrl.plant.kresling import bouc_wen_update, dphi_dL, phi_of_length
from hybridrl.plant.linearize import equilibrium_state

F64 = torch.float64


def random_q(p, count, g, dtype=F64):
    lo, hi = (torch.tensor(v, dtype=F64) for v in joint_limits(p))
    q = torch.empty(count, p.nq, dtype=F64)
    q[:, 0::2] = lo + torch.rand(count, p.n, generator=g, dtype=F64) * (hi - lo)
    q[:, 1::2] = p.L_min + torch.rand(count, p.n, generator=g, dtype=F64) * (p.L_max - p.L_min)
    return q.to(dtype)


def random_state(p, count, g, speed=1.0):
    """States at random postures (lengths well inside the box) at the holding pressures, with
    joint speeds ~speed rad/s, bellows speeds ~0.05 speed m/s and z in (-0.9, 0.9)."""
    q = random_q(p, count, g)
    q[:, 1::2] = 0.060 + 0.012 * torch.rand(count, p.n, generator=g, dtype=F64)
    x, _ = equilibrium_state(p, q)
    q, _, P, _ = split_state(p, x)
    qd = speed * torch.randn(count, p.nq, generator=g, dtype=F64)
    qd[:, 1::2] *= 0.05
    z = 1.8 * torch.rand(count, p.n, generator=g, dtype=F64) - 0.9
    return join_state(p, q, qd, P, z)


def conservative(n):
    """The conservative model: alpha = 1 (no hysteresis), no damping."""
    return presets(n, alpha=1.0, damp_theta=(0.0,) * 5, damp_L=0.0)


# ---------------------------------------------------------------------------------------------
# M(q) and C(q, q')
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_mass_matrix_symmetric_positive_definite(n):
    p = presets(n)
    q = random_q(p, 200, torch.Generator().manual_seed(n))
    M = mass_matrix(p, q)
    assert (M - M.transpose(-1, -2)).abs().max() <= 1e-15 * M.abs().max()
    ev = torch.linalg.eigvalsh(M)
    assert ev.min() > 0, f"smallest eigenvalue {ev.min().item():.3e}"
    # positive definite with margin: smallest eigenvalue vs the largest (condition number)
    assert (ev[:, 0] / ev[:, -1]).min() > 1e-6


@pytest.mark.parametrize("n", [2, 3, 5])
def test_mdot_minus_2c_is_skew_along_trajectories(n):
    """M' - 2C skew-symmetric at the states of a simulated trajectory, with M' the central
    finite difference of M along the trajectory's velocity, (M(q + e q') - M(q - e q')) / 2e."""
    p = presets(n)
    g = torch.Generator().manual_seed(10 + n)
    x = random_state(p, 4, g, speed=2.0)
    u = torch.zeros(4, p.nq, dtype=F64)
    u[:, 0::2] = 2.0 * torch.randn(4, p.n, generator=g, dtype=F64)
    worst, scale = 0.0, 0.0
    eps = 1e-6
    for k in range(60):
        x = step(p, x, u)
        if k % 10:
            continue
        q, qd, _, _ = split_state(p, x)
        Md = (mass_matrix(p, q + eps * qd) - mass_matrix(p, q - eps * qd)) / (2 * eps)
        S = Md - 2 * coriolis_matrix(p, q, qd)
        worst = max(worst, (S + S.transpose(-1, -2)).abs().max().item())
        scale = max(scale, Md.abs().max().item())
    assert scale > 1e-3, "the trajectory barely moves"
    assert worst < 1e-8 * scale, f"|S + S^T| = {worst:.3e} against |M'| = {scale:.3e}"


# ---------------------------------------------------------------------------------------------
# Energy
# ---------------------------------------------------------------------------------------------
def _power(p, x, u):
    """dE/dt = grad E(x) . f(x, u) by autograd, and the terms' magnitude for the scale."""
    x = x.detach().requires_grad_(True)
    (grad,) = torch.autograd.grad(energy(p, x).sum(), x)
    terms = grad * derivative(p, x.detach(), u)
    return terms.sum(-1), terms.abs().sum(-1)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_power_balance_of_the_continuous_model(n):
    """Exact energy balance of x' = f(x, u) with the valves shut and no torque:
    conservative model dE/dt = 0; full model dE/dt = -q'^T B q' - the Bouc-Wen dissipation
    (1 - alpha) K_phi beta |z| z psi' (1 + sign(z psi')) / A  (gamma = beta, A = 2 beta)."""
    g = torch.Generator().manual_seed(20 + n)
    pc = conservative(n)
    x = random_state(pc, 64, g, speed=3.0)
    u = torch.zeros(64, pc.nq, dtype=F64)
    dE, mag = _power(pc, x, u)
    assert (dE.abs() <= 1e-12 * mag).all(), f"conservative dE/dt up to {dE.abs().max():.3e} W"

    p = presets(n)
    dE, mag = _power(p, x, u)
    q, qd, _, z = split_state(p, x)
    B = torch.tensor([[d, p.damp_L] for d in p.damp_theta], dtype=F64).flatten()
    psid = dphi_dL(p, q[:, 1::2]) * qd[:, 1::2]
    zp = z * psid
    hyst = ((1 - p.alpha) * p.K_phi * p.beta_bw * z.abs() * zp * (1 + torch.sign(zp))
            / (2 * p.beta_bw)).sum(-1)
    expected = -(B * qd * qd).sum(-1) - hyst
    assert (expected < 0).all()
    assert ((dE - expected).abs() <= 1e-12 * mag).all(), "full-model power balance"


ENERGY_DRIFT_BOUND = 0.15  # of the peak kinetic energy, production step over 2 s (see test)


@pytest.mark.parametrize("n, g", [(1, 9.81), (2, 9.81), (3, 0.0)])
def test_energy_conserved_by_the_conservative_model(n, g):
    """2 s of free motion (u = 0: valves shut, no torque) of the conservative model with the
    production ``step``.  The drift max_t |E(t) - E(0)| is measured against the peak kinetic
    energy of the motion (the total E is dominated by the gas's internal energy, ~100 J, which
    would make any drift look small).  At N = 3 under gravity the unheld pitch joint folds the
    chain onto the bellows' end stops within 2 s, and the stops dissipate by design, so N = 3
    moves without gravity.  Measured (seeds below): N = 1 up to 0.05, N = 2 up to 0.11 (mostly
    the multirate refresh of the rigid terms: 0.004 with rigid_every = 1), N = 3 up to 0.03.
    The scheme is first order: the drift must shrink when the substeps are refined (an
    inconsistency between ``energy`` and the dynamics would not)."""
    p = presets(n, alpha=1.0, damp_theta=(0.0,) * 5, damp_L=0.0, g=g)
    gen = torch.Generator().manual_seed(30 + n)
    x0 = random_state(p, 4, gen, speed=0.5 if g > 0 else 2.0)
    u = torch.zeros(4, p.nq, dtype=F64)

    def drift(substeps, rigid_every, steps, checkpoint):
        """max |E - E0| / max T over the first ``checkpoint`` and all ``steps`` steps."""
        x, E0 = x0, energy(p, x0)
        dE = T = torch.zeros(4, dtype=F64)
        for k in range(steps):
            x = step(p, x, u, substeps=substeps, rigid_every=rigid_every)
            q, qd, _, _ = split_state(p, x)
            assert (q[:, 1::2] > p.L_min).all() and (q[:, 1::2] < p.L_max).all(), (
                "the motion reached an end stop (which dissipates by design)")
            dE = torch.maximum(dE, (energy(p, x) - E0).abs())
            T = torch.maximum(T, 0.5 * (qd.unsqueeze(-2) @ mass_matrix(p, q)
                                        @ qd.unsqueeze(-1)).flatten())
            if k + 1 == checkpoint:
                early = dE / T
        return early, dE / T

    coarse, rel = drift(None, None, 400, 60)  # the production scheme, 2 s
    assert (rel < ENERGY_DRIFT_BOUND).all(), (
        f"N={n}: energy drift {rel.tolist()} of the peak kinetic energy over 2 s "
        f"(bound {ENERGY_DRIFT_BOUND})")
    fine, _ = drift(4 * p.substeps, 1, 60, 60)
    assert (fine < 0.35 * coarse).all(), (
        f"N={n}: drift over 0.3 s does not converge: {coarse.tolist()} -> {fine.tolist()}")


@pytest.mark.parametrize("n", [1, 2, 3])
def test_full_model_never_gains_energy_with_valves_shut(n):
    p = presets(n)
    g = torch.Generator().manual_seed(40 + n)
    x = random_state(p, 16, g, speed=2.0)
    u = torch.zeros(16, p.nq, dtype=F64)
    E = energy(p, x)
    E_start = E
    worst = -math.inf
    for _ in range(400):
        x = step(p, x, u)
        E1 = energy(p, x)
        worst = max(worst, ((E1 - E) / E.abs()).max().item())
        E = E1
    assert worst <= 1e-13, f"N={n}: energy rose by {worst:.3e} of |E| in one step"
    assert (E < E_start).all()


def test_adiabatic_invariant_per_bellows():
    """Valves shut: (P + P_atm) V^kappa stays constant per bellows along a trajectory (eq. 4)."""
    p = presets(3)
    g = torch.Generator().manual_seed(50)
    x = random_state(p, 8, g, speed=2.0)
    u = torch.zeros(8, p.nq, dtype=F64)
    u[:, 0::2] = 0.5 * torch.randn(8, p.n, generator=g, dtype=F64)  # torques move the chain

    def invariant(x):
        _, _, P, _ = split_state(p, x)
        return (P + p.P_atm) * volume(p, x[:, 2::6]) ** p.kappa

    I0, L0 = invariant(x), x[:, 2::6]
    for _ in range(200):
        x = step(p, x, u)
    assert torch.isfinite(x).all()
    assert (x[:, 2::6] - L0).abs().max() > 1e-3, "the bellows did not move"
    rel = ((invariant(x) - I0) / I0).abs().max().item()
    assert rel < 1e-12, f"(P + P_atm) V^kappa drifted by {rel:.3e}"


def test_step_stays_finite_under_constant_in_range_torque():
    p = presets(3)
    g = torch.Generator().manual_seed(50)
    x = random_state(p, 8, g, speed=2.0)
    u = torch.zeros(8, p.nq, dtype=F64)
    u[:, 0::2] = 3.0 * torch.randn(8, p.n, generator=g, dtype=F64)
    assert (u.abs() <= p.tau_max).all()
    for _ in range(200):
        x = step(p, x, u)
    assert torch.isfinite(x).all(), "non-finite state under in-range inputs"


# ---------------------------------------------------------------------------------------------
# Bouc-Wen hysteresis (eq. 3)
# ---------------------------------------------------------------------------------------------
def test_bouc_wen_stays_in_range_under_violent_input():
    p = presets(3)
    g = torch.Generator().manual_seed(60)
    z = 2 * torch.rand(4096, generator=g, dtype=F64) - 1
    for scale in (1e-4, 1e-2, 1.0, 1e3):
        for _ in range(20):
            z = bouc_wen_update(p, z, scale * torch.randn(4096, generator=g, dtype=F64))
            assert (z.abs() <= 1.0).all() and torch.isfinite(z).all()
    x = random_state(p, 16, g, speed=5.0)
    lim = torch.tensor([p.tau_max, p.mdot_max] * p.n, dtype=F64)
    for _ in range(100):  # bang-bang inputs beyond saturation, switching every step
        u = 2 * lim * torch.sign(torch.randn(16, p.nq, generator=g, dtype=F64))
        x = step(p, x, u)
        assert torch.isfinite(x).all() and (x[:, 5::6].abs() <= 1.0).all()


def _loop(p, period_steps, cycles=3):
    """Drive ``bouc_wen_update`` by L(t) = L_mid + a sin(2 pi t / T) over the box; returns
    (phi, z) of the last cycle, closed (first sample = last sample's successor)."""
    L_mid, a = 0.5 * (p.L_min + p.L_max), 0.45 * (p.L_max - p.L_min)
    t = torch.arange(cycles * period_steps + 1, dtype=F64) / period_steps
    phi = phi_of_length(p, L_mid + a * torch.sin(2 * math.pi * t))
    z = torch.zeros((), dtype=F64)
    zs = [z]
    for dpsi in phi.diff():
        z = bouc_wen_update(p, z, dpsi)
        zs.append(z)
    zs = torch.stack(zs)
    return phi[-period_steps - 1:], zs[-period_steps - 1:]


def test_hysteresis_loop_is_closed_with_positive_area():
    p = presets(3)
    phi, z = _loop(p, 2000)
    assert abs(z[-1] - z[0]) < 1e-9, f"loop not closed: z {z[0]:.3e} -> {z[-1]:.3e}"
    # work done on the crease per cycle: oint tau dphi = (1 - alpha) K_phi oint z dphi > 0
    area = (0.5 * (z[1:] + z[:-1]) * phi.diff()).sum()
    dphi = phi.max() - phi.min()
    assert area > 0, f"loop area {area.item():.3e}"
    # the exact update saturates z within ~1/(2 beta) rad, so the loop is nearly rectangular
    assert 0.8 * 2 * dphi < area < 2 * dphi
    # rate independence: a cycle sampled twice as finely traces the same loop
    phi2, z2 = _loop(p, 4000)
    area2 = (0.5 * (z2[1:] + z2[:-1]) * phi2.diff()).sum()
    assert abs(area2 - area) < 1e-3 * area


# ---------------------------------------------------------------------------------------------
# derivative vs step; dtypes; batches
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 3])
def test_derivative_matches_finite_differences_of_step(n):
    p = presets(n)
    g = torch.Generator().manual_seed(70 + n)
    x = random_state(p, 8, g, speed=1.0)
    x[:, 4::6] = x[:, 4::6].clamp_min(2e3)  # no venting cut-off at 0 gauge
    lim = torch.tensor([p.tau_max, p.mdot_max] * p.n, dtype=F64)
    u = 0.5 * lim * (2 * torch.rand(8, p.nq, generator=g, dtype=F64) - 1)
    f = derivative(p, x, u)
    scale = f.abs().amax(0) + 1e-12  # per state component

    def err(dt):
        return (((step(p, x, u, dt=dt) - x) / dt - f).abs() / scale).max().item()

    # the forward difference is first order: the angle's error is dt q''/2 against q', large
    # for the unheld joints (q'' ~ 1e4 rad/s^2), so check the limit and the order
    e6, e7 = err(1e-6), err(1e-7)
    assert e7 < 2e-3, f"finite difference of step vs derivative: {e7:.3e} (relative)"
    assert 0.05 * e6 < e7 < 0.2 * e6, f"not first-order convergent: {e6:.3e} -> {e7:.3e}"


def test_float32_follows_float64():
    p = presets(3)
    q = random_q(p, 64, torch.Generator().manual_seed(80))
    for f in (mass_matrix, gravity):
        ref = f(p, q)
        out = f(p, q.float())
        assert out.dtype == torch.float32
        rel = ((out.double() - ref).abs().max() / ref.abs().max()).item()
        assert rel < 1e-5, f"{f.__name__}: float32 differs by {rel:.3e}"


def test_batch_of_one_equals_batch_of_many():
    p = presets(3)
    g = torch.Generator().manual_seed(90)
    x = random_state(p, 7, g, speed=2.0)
    q, qd, _, _ = split_state(p, x)
    u = torch.randn(7, p.nq, generator=g, dtype=F64) * 0.1
    calls = {
        "mass_matrix": lambda s: mass_matrix(p, q[s]),
        "gravity": lambda s: gravity(p, q[s]),
        "coriolis": lambda s: coriolis(p, q[s], qd[s]),
        "derivative": lambda s: derivative(p, x[s], u[s]),
    }
    for name, fn in calls.items():  # identical, not merely close (DESIGN.md)
        many = fn(slice(None))
        for b in range(7):
            one = fn(slice(b, b + 1))
            assert one.shape[0] == 1
            assert torch.equal(one[0], many[b]), f"{name}: batch of one differs at {b}"
            single = fn(b)  # unbatched [2N] / [6N]: equal to round-off (coriolis differs in ulps)
            torch.testing.assert_close(single, many[b], rtol=1e-14, atol=1e-15, msg=name)
        # extra leading dimensions
        two = {"mass_matrix": lambda: mass_matrix(p, q.view(7, 1, -1).expand(7, 2, -1)),
               "gravity": lambda: gravity(p, q.view(7, 1, -1).expand(7, 2, -1)),
               "coriolis": lambda: coriolis(p, q.view(7, 1, -1).expand(7, 2, -1),
                                            qd.view(7, 1, -1).expand(7, 2, -1)),
               "derivative": lambda: derivative(p, x.view(7, 1, -1).expand(7, 2, -1),
                                                u.view(7, 1, -1).expand(7, 2, -1))}[name]()
        torch.testing.assert_close(two[:, 1], many, rtol=1e-14, atol=1e-14, msg=name)


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_wrong_shapes_raise_value_error_naming_the_shape():
    p = presets(3)
    q, x, u = torch.zeros(6, dtype=F64), torch.zeros(18, dtype=F64), torch.zeros(6, dtype=F64)
    for fn, args, bad in [
        (mass_matrix, (p, q[:5]), "5"), (gravity, (p, torch.zeros(2, 7, dtype=F64)), "7"),
        (coriolis, (p, q[:4], q[:4]), "4"), (derivative, (p, x[:17], u), "17"),
        (derivative, (p, x, u[:5]), "5"), (energy, (p, torch.zeros(3, 12, dtype=F64)), "12"),
        (step, (p, x[:16], u), "16"),
    ]:
        with pytest.raises(ValueError, match=bad) as info:
            fn(*args)
        assert "expected" in str(info.value)


def test_wrong_velocity_shape_raises_value_error():
    p = presets(3)
    with pytest.raises(ValueError, match="5"):
        coriolis(p, torch.zeros(6, dtype=F64), torch.zeros(5, dtype=F64))


@pytest.mark.parametrize("field, value", [
    ("m_plate", -0.03), ("m_ee", -0.1), ("m_wall", -0.02), ("payload", -0.25),
    ("m_motor", (0.3, -0.3, 0.25)), ("mass_scale", -1.0),
])
def test_params_reject_negative_masses(field, value):
    with pytest.raises(ValueError, match=field):
        presets(3, **{field: value})


@pytest.mark.parametrize("n", [0, 6, -1])
def test_params_reject_n_out_of_range(n):
    with pytest.raises(ValueError, match=r"n=.*1\.\.5"):
        presets(n)
    with pytest.raises(ValueError, match=r"n=.*1\.\.5"):
        ArmParams(n=n, link_lengths=(0.05,) * 6, m_motor=(0.3,) * 6, damp_theta=(0.02,) * 6)


def test_params_reject_length_box_outside_the_kresling_reach():
    with pytest.raises(ValueError, match="b_crease") as info:
        presets(3, b_crease=0.07)  # L_max = 79 mm beyond the fully extended length b
    assert "L box" in str(info.value) or "L_max" in str(info.value)
    with pytest.raises(ValueError, match="b_crease"):
        presets(3, b_crease=0.10)  # fully folded length sqrt(b^2 - 4R^2) above L_min
