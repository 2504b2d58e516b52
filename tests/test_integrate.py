"""Tests of the integrator ``hybridrl.plant.step`` and its batch-last rigid-body fast path."""

from __future__ import annotations

import pytest
import torch

from hybridrl.plant import coriolis, energy, gravity, mass_matrix, presets, step
from hybridrl.plant.chamber import feedback_linearizing_flow, volume
from hybridrl.plant.dynamics import rigid_terms, split_state
from hybridrl.plant.integrate import _bouc_wen
from hybridrl.plant.kresling import bouc_wen_update
from hybridrl.plant.linearize import equilibrium_state, holding_inputs

F64 = torch.float64
# largest closed-loop error over a 0.2 s transient allowed for the defaults (docs/integrator_study.md)
TRANSIENT_TOL = {"theta": 3e-3, "L": 2e-4, "P": 500.0}


def _perturbed_states(p, B, seed=0, dtype=F64):
    """States near rest at random postures inside the box, with small velocities."""
    g = torch.Generator().manual_seed(seed)
    q = torch.zeros(B, p.nq, dtype=F64)
    q[:, 0::2] = 0.5 * torch.randn(B, p.n, generator=g, dtype=F64)
    q[:, 1::2] = 0.060 + 0.010 * torch.rand(B, p.n, generator=g, dtype=F64)
    x, u = equilibrium_state(p, q)
    x = x.clone()
    x[:, 1::6] += 0.1 * torch.randn(B, p.n, generator=g, dtype=F64)
    x[:, 3::6] += 0.003 * torch.randn(B, p.n, generator=g, dtype=F64)
    x[:, 4::6] = x[:, 4::6].clamp(0.0, p.P_max)
    x[:, 5::6] = 0.4 * torch.rand(B, p.n, generator=g, dtype=F64) - 0.2
    u = u + torch.randn(B, p.nq, generator=g, dtype=F64) * torch.tensor([0.02, 1e-4] * p.n, dtype=F64)
    return x.to(dtype), u.to(dtype)


class _PD:
    """Gravity-feedforward PD on tau, length PD -> feedback-linearizing flow (the study's loop)."""

    def __init__(self, p, q_star, w_theta=15.0, w_L=10.0):
        self.p, self.q_star = p, q_star
        self.tau0, self.P0 = holding_inputs(p, q_star)
        Mii = mass_matrix(p, q_star).diagonal(dim1=-2, dim2=-1)
        self.kp, self.kd = Mii[:, 0::2] * w_theta**2, Mii[:, 0::2] * 2 * w_theta
        self.kp_L, self.kd_L = Mii[:, 1::2] * w_L**2 / p.area, Mii[:, 1::2] * 2 * w_L / p.area

    def __call__(self, x):
        p = self.p
        q, qd, P, _ = split_state(p, x.to(F64))
        th, L, thd, Ld = q[:, 0::2], q[:, 1::2], qd[:, 0::2], qd[:, 1::2]
        tau = self.tau0 + self.kp * (self.q_star[:, 0::2] - th) - self.kd * thd
        P_cmd = (self.P0 + self.kp_L * (self.q_star[:, 1::2] - L) - self.kd_L * Ld).clamp(0, p.P_max)
        mdot = feedback_linearizing_flow(p, L, Ld, P, P_cmd)
        return torch.stack([tau, mdot], -1).flatten(-2).to(x.dtype)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_rigid_terms_match_jacobian_formulation(n):
    """CRBA/RNEA fast path == M(q), C(q, q') q' + G(q) from the body Jacobians (float64)."""
    p = presets(n)
    g = torch.Generator().manual_seed(n)
    q = torch.randn(5, p.nq, generator=g, dtype=F64)
    q[:, 1::2] = 0.054 + 0.025 * torch.rand(5, p.n, generator=g, dtype=F64)
    qd = torch.randn(5, p.nq, generator=g, dtype=F64)
    M, b = rigid_terms(p, q, qd)
    torch.testing.assert_close(M, mass_matrix(p, q), rtol=0, atol=1e-12)
    torch.testing.assert_close(b, coriolis(p, q, qd) + gravity(p, q), rtol=0, atol=1e-12)


def test_bouc_wen_exact_update_matches_reference_and_keeps_z_at_zero_increment():
    p = presets(1)
    z = torch.linspace(-1, 1, 21, dtype=F64).repeat_interleave(40)
    d = torch.linspace(-0.04, 0.04, 40, dtype=F64).repeat(21)
    torch.testing.assert_close(_bouc_wen(p.beta_bw, z, d), bouc_wen_update(p, z, d), rtol=0, atol=1e-14)
    z0 = torch.tensor([-0.7, 0.0, 0.3, 1.0], dtype=F64)
    torch.testing.assert_close(_bouc_wen(p.beta_bw, z0, torch.zeros_like(z0)), z0, rtol=0, atol=1e-15)


def test_batch_of_one_equals_batch_of_many():
    p = presets(3)
    x, u = _perturbed_states(p, 6, seed=1)
    xb = x.clone()
    for _ in range(10):
        xb = step(p, xb, u)
    for i in range(6):
        xi = x[i:i + 1].clone()
        for _ in range(10):
            xi = step(p, xi, u[i:i + 1])
        torch.testing.assert_close(xi[0], xb[i], rtol=0, atol=1e-12)
    # an unbatched state [6N] and leading batch shapes [2, 3] work too
    torch.testing.assert_close(step(p, x[0], u[0]), step(p, x[:1], u[:1])[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(step(p, x.view(2, 3, -1), u.view(2, 3, -1)).view(6, -1), step(p, x, u),
                               rtol=0, atol=1e-12)


def test_float32_follows_float64():
    """100 steps (0.5 s) near rest: float32 within 1e-3 rad, 0.02 mm, 20 Pa, 0.02 of float64."""
    p = presets(3)
    x, u = _perturbed_states(p, 8, seed=2)
    x64, x32 = x.clone(), x.float()
    for _ in range(100):
        x64 = step(p, x64, u)
        x32 = step(p, x32, u.float())
    assert x32.dtype == torch.float32
    d = (x32.double() - x64).abs().unflatten(-1, (p.n, 6)).amax((0, 1))
    assert d[0] < 1e-3 and d[2] < 2e-5 and d[4] < 20.0 and d[5] < 0.02, d


def test_defaults_follow_fine_reference_in_closed_loop():
    """0.2 s of the study's closed loop from home: the validated defaults vs 100 substeps
    (rigid terms every substep, float64), largest error over the run (the transient)."""
    p = presets(3)
    g = torch.Generator().manual_seed(3)
    q_home = torch.zeros(2, p.nq, dtype=F64)
    q_home[:, 1::2] = p.L_rest
    x0, _ = equilibrium_state(p, q_home)
    x0[:, 4::6] = x0[:, 4::6].clamp(0.0, p.P_max)
    q_star = q_home.clone()
    q_star[:, 0::2] = 0.6 * (2 * torch.rand(2, p.n, generator=g, dtype=F64) - 1)
    q_star[:, 1::2] = 0.058 + 0.017 * torch.rand(2, p.n, generator=g, dtype=F64)
    ctrl = _PD(p, q_star)
    xa, xr = x0.clone(), x0.clone()
    err = torch.zeros(p.n, 6, dtype=F64)
    for _ in range(40):
        xa = step(p, xa, ctrl(xa))
        xr = step(p, xr, ctrl(xr), substeps=100, rigid_every=1)
        err = torch.maximum(err, (xa - xr).abs().unflatten(-1, (p.n, 6)).amax(0))
    e = err.amax(0)
    assert e[0] < TRANSIENT_TOL["theta"] and e[2] < TRANSIENT_TOL["L"] and e[4] < TRANSIENT_TOL["P"], e


def test_box_clip_holds_and_removes_velocity_into_the_stop():
    p = presets(3)
    x, _ = _perturbed_states(p, 4, seed=4)
    x[:2, 3::6] = 2.0  # fast extension into L_max
    x[2:, 3::6] = -2.0  # fast retraction into L_min
    u = torch.zeros(4, p.nq, dtype=F64)
    u[:2, 1::2] = p.mdot_max  # keep inflating the first two
    for _ in range(40):
        x = step(p, x, u)
        L, Ld = x[:, 2::6], x[:, 3::6]
        assert (L >= p.L_min).all() and (L <= p.L_max).all()
        assert (Ld[L >= p.L_max - 1e-7] <= 1e-9).all()
        assert (Ld[L <= p.L_min + 1e-7] >= -1e-9).all()
    # pressed against the stop by about 8 P_max: on it or within a chatter of 0.2 mm
    assert (x[:2, 4::6] > 5 * p.P_max).all()
    assert (x[:2, 2::6] > p.L_max - 2e-4).all()


def test_pressure_at_the_stop_does_not_pump_the_joints():
    """Conservative model, bellows held at L_max by 3x P_max, valves shut: energy never grows."""
    p = presets(3)
    pc = p.replace(alpha=1.0, damp_L=0.0, damp_theta=(0.0,) * p.n)
    x, _ = _perturbed_states(pc, 4, seed=5)
    x[:, 2::6] = pc.L_max
    x[:, 4::6] = 3 * pc.P_max
    u = torch.zeros(4, pc.nq, dtype=F64)
    E0 = energy(pc, x)
    for _ in range(60):
        x = step(pc, x, u)
        assert (energy(pc, x) <= E0 + 1e-3 * (1 + E0.abs())).all()
    assert (x[:, 1::6].abs() < 20).all()


def test_z_stays_in_range_under_violent_input():
    p = presets(3)
    x, _ = _perturbed_states(p, 16, seed=6)
    g = torch.Generator().manual_seed(6)
    lim = torch.tensor([p.tau_max, p.mdot_max] * p.n, dtype=F64)
    for _ in range(50):
        u = torch.sign(torch.randn(16, p.nq, generator=g, dtype=F64)) * lim * 3  # saturates
        x = step(p, x, u)
        assert torch.isfinite(x).all()
        z = x[:, 5::6]
        assert (z.abs() <= 1.0).all()


def test_adiabatic_invariant_with_valves_shut():
    """(P + P_atm) V^kappa is conserved to round-off with the valves shut (eq. 4)."""
    p = presets(3)
    x, _ = _perturbed_states(p, 8, seed=7)
    x[:, 3::6] += 0.05  # move the bellows
    x[:, 4::6] += 5e3
    u = torch.zeros(8, p.nq, dtype=F64)
    u[:, 0::2] = holding_inputs(p, split_state(p, x)[0])[0]

    def invariant(x):
        return (x[:, 4::6] + p.P_atm) * volume(p, x[:, 2::6]) ** p.kappa

    I0 = invariant(x)
    for _ in range(100):
        x = step(p, x, u)
    assert (x[:, 2::6] - split_state(p, x)[0][:, 1::2]).abs().max() == 0
    torch.testing.assert_close(invariant(x), I0, rtol=1e-12, atol=0)


def test_step_rejects_bad_shapes():
    p = presets(3)
    x, u = _perturbed_states(p, 4)
    with pytest.raises(ValueError, match="x has shape"):
        step(p, x[:, :17], u)
    with pytest.raises(ValueError, match="u has shape"):
        step(p, x, u[:, :5])
    with pytest.raises(ValueError, match="do not broadcast"):
        step(p, x, u[:3])
    with pytest.raises(ValueError, match="substeps"):
        step(p, x, u, substeps=0)
    with pytest.raises(TypeError):
        step(p, x.numpy(), u)


def test_incoming_length_beyond_the_box_is_projected_not_exploded():
    import torch

    from hybridrl.plant import presets, step
    from hybridrl.plant.linearize import equilibrium_state

    p = presets(3)
    q = torch.tensor([[0.4, 0.0785, 1.0, 0.077, -2.0, 0.065]], dtype=torch.float64)
    x, u = equilibrium_state(p, q)
    x[0, 2] = p.L_max + 5e-4  # a kicked state beyond the stop (eq. 1 near its singularity)
    for _ in range(50):
        x = step(p, x, u)
    assert torch.isfinite(x).all()
    assert p.L_min <= x[0, 2].item() <= p.L_max


def test_compiled_step_follows_the_eager_step_including_the_end_stops():
    """``compiled_step`` (torch.compile of the same blocks, end-stop passes without the early
    exit) in float32 stays as close to the float64 eager step as the float32 eager step does,
    over 30 steps from states driven into both stops and from ordinary states (the stop
    impulses make the float32 round-off grow, so the yardstick is the eager float32 error, not
    a fixed tolerance); the stops hold in the compiled step too."""
    from hybridrl.plant.integrate import compiled_step

    p = presets(3)
    x, u = _perturbed_states(p, 8, seed=7)
    x[:2, 3::6] = 2.0  # fast extension into L_max, kept inflating
    x[2:4, 3::6] = -2.0  # fast retraction into L_min
    u[:2, 1::2] = p.mdot_max
    u32 = u.float()
    cs = compiled_step(p)
    xd, xe, xc = x.clone(), x.float(), x.float()
    scale = torch.tensor([1.0, 1.0, 1e-3, 1e-2, 1e5, 1.0] * p.n, dtype=F64)  # rad, rad/s, m, m/s, Pa
    err_e = err_c = torch.zeros(6, dtype=F64)
    for _ in range(30):
        xd, xe, xc = step(p, xd, u), step(p, xe, u32), cs(xc, u32)
        L = xc[:, 2::6]
        assert (L >= p.L_min).all() and (L <= p.L_max).all()
        per = lambda y: ((y.double() - xd).abs() / scale).amax(0).view(p.n, 6).amax(0)
        err_e, err_c = torch.maximum(err_e, per(xe)), torch.maximum(err_c, per(xc))
    assert (err_e > 0).all()  # the yardstick is not vacuous
    assert (err_c <= 3 * err_e + 1e-6).all(), f"compiled {err_c.tolist()} vs eager float32 {err_e.tolist()}"
    with pytest.raises(ValueError, match="flat batches"):
        cs(x[0].float(), u32[0])
