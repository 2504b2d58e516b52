"""The calibration figures of docs/model.md, computed by the model (hybridrl.plant.calibration).

Tight tolerances for the figures the parameters are calibrated to; for the figures the model
cannot match, the value the model gives within a stated band, with the reason in a comment
(and docs/model.md).  Coupling statistics use 500 configurations here (4,000 in the report).
"""

import math

import pytest
import torch

from hybridrl.plant import kresling, presets
from hybridrl.plant import calibration as C
from hybridrl.plant.kinematics import bodies, joint_limits, segment_frames

torch.set_num_threads(1)
P3 = presets(3)


@pytest.fixture(scope="module")
def coupling():
    q = C.sample_configurations(P3, 500, torch.Generator().manual_seed(123))
    r = C.normalized_mass_matrix(P3, q)
    return q, r, C.coupling_stats(P3, r)


# --- hysteresis (eqs. 2-3) -------------------------------------------------------------------
def test_hysteresis_loss_on_the_window():
    assert P3.alpha == 0.985 and P3.beta_bw == 50 and P3.n_bw == 1
    loss = C.hysteresis_loss(P3)
    assert abs(loss - C.PAPER["hysteresis_loss"]) < 0.002  # 4.95 % within 0.2 points


def test_hysteresis_loop_closes_and_loss_depends_on_the_window():
    L, F = C.hysteresis_loop(P3, cycles=3)
    # the periodic loop: the last two cycles coincide, the loop closes at its start
    assert torch.allclose(F[-1], F[-2], rtol=0, atol=1e-9 * F.abs().max().item())
    assert F[-1, 1, -1].item() == pytest.approx(F[-1, 0, 0].item(), abs=1e-9)
    # retracting branch lies below the extending one (the crease dissipates)
    assert (F[-1, 0] - F[-1, 1].flip(0)).min().item() >= -1e-12
    # window dependence: wider windows lose less (loop area ~ stroke, work ~ stroke^2)
    losses = [C.hysteresis_loss(P3, (P3.L_rest, hi)) for hi in (0.070, 0.0748, 0.078)]
    assert losses[0] > losses[1] > losses[2]
    # alpha = 1 has no loop at all
    assert abs(C.hysteresis_loss(P3.replace(alpha=1.0))) < 1e-9


def test_window_is_the_solved_one():
    L_w = C.solve_hysteresis_window(P3)
    assert abs(L_w - C.HYSTERESIS_WINDOW[1]) < 1e-4  # stored window rounded to 0.1 mm
    assert C.HYSTERESIS_WINDOW[0] == P3.L_rest


# --- chamber (eq. 4) -------------------------------------------------------------------------
def test_chamber_slopes_at_home():
    s = C.chamber_slopes(P3)
    mean = sum(s["dPdot_dLdot"]) / P3.n
    assert mean == pytest.approx(-1.4e6, rel=0.02)
    # per bellows the holding pressure differs (gravity load), so the slope spreads a little
    for v in s["dPdot_dLdot"]:
        assert v == pytest.approx(-1.4e6, rel=0.03)
    assert max(abs(v) for v in s["dPdot_dP"]) < 1e-12  # pure integrator at L' = 0
    assert C.solve_dead_volume(P3) == pytest.approx(P3.V_dead, rel=1e-3)


# --- modes at home ---------------------------------------------------------------------------
def test_bellows_mode_at_home():
    m = C.bellows_mode(P3)
    assert m["freq_hz"] == pytest.approx(14.35, rel=0.01)
    assert m["zeta"] < 0.05  # lightly damped
    assert m["bellows_share"] > 0.9  # a bellows mode, not a joint mode
    # it is the lowest oscillatory mode of the full linearization
    osc = [x for x in C.modes(P3) if x["freq_hz"] > 1e-6]
    assert min(x["freq_hz"] for x in osc) == pytest.approx(m["freq_hz"])


def test_fastest_mode_at_home():
    w = C.fastest_mode_rad_s(P3)
    assert w == pytest.approx(430.0, rel=0.02)
    fast = max(C.modes(P3), key=lambda x: abs(x["lam"]))
    assert fast["bellows_share"] > 0.9  # the top bellows on its gas + crease spring


def test_fastest_mode_needs_the_gas_spring():
    """Without the chamber in the state (P = P_cmd, the slow model) the mode near 430 rad/s is
    gone: it rides on the gas spring A^2 kappa (P + P_atm) / V (paper, two-timescale MPC)."""
    from hybridrl.plant.linearize import linearize_slow

    A, _, _, _ = linearize_slow(P3, C.home_configuration(P3))
    assert torch.linalg.eigvals(A).abs().max().item() < 0.8 * C.fastest_mode_rad_s(P3)


# --- inertial coupling -----------------------------------------------------------------------
def test_calibrated_coupling_medians(coupling):
    _, _, st = coupling
    # calibrated (with the diagonal counted, DESIGN.md's reading); 500 draws add ~0.01 noise
    assert abs(st["coupling_bellows_bellows_median"] - 0.708) < 0.03
    assert abs(st["coupling_joint_joint_median"] - 0.535) < 0.03


def _carried_mass(p):
    """m_i: total mass moved by the prismatic coordinate L_i (bodies at or above it)."""
    bs = bodies(p)
    return [sum(b.mass for b in bs if b.frame >= 2 * i + 1) for i in range(p.n)]


def test_bellows_coupling_closed_form(coupling):
    """Prismatic columns of the body Jacobians are the bellows axes e_i, so
    r(L_i, L_j) = |e_i . e_j| sqrt(m_j / m_i) for i < j: the block depends on q only through
    the axis angles, i.e. (own-axis yaw layout) through the pitch angle theta_2."""
    q, r, _ = coupling
    m = _carried_mass(P3)
    R, _, _ = segment_frames(P3, q)
    e = R[..., :, :, 2]
    for i in range(3):
        for j in range(i + 1, 3):
            expect = (e[:, i] * e[:, j]).sum(-1).abs() * math.sqrt(m[j] / m[i])
            assert torch.allclose(r[:, 2 * i + 1, 2 * j + 1], expect, atol=1e-12)
    # e_1 . e_2 = cos(theta_2): the minimum of |cos| over the pitch box
    assert torch.allclose((e[:, 0] * e[:, 1]).sum(-1), torch.cos(q[:, 2]), atol=1e-12)


def test_uncalibratable_coupling_figures(coupling):
    """Figures the own-axis yaw layout cannot reach (docs/model.md, calibration table).

    * bellows-bellows minimum (paper 0.487): r(L1, L3) = |cos theta_2| sqrt(m3/m1) and the
      touching angle of joint 2, 2 atan(40/30) = 1.855 rad, admits theta_2 = pi/2 where the
      entry vanishes; the paper's minimum needs |theta_2| <= acos(0.487 sqrt(m1/m3)).
    * cross-class median (paper 0.111) and per-joint means (yaw 0.523, pitch 0.062): a yaw
      joint turns about the segment's own axis, so its velocity field is normal to the bend
      plane while every bellows moves in it; only the off-axis end-effector mass couples
      them.  The pitch joint instead moves the chain in the bend plane, and couples to
      bellows 1 through the horizontal offset of the centre of mass (~|sin theta_2|).
    Bands: what this model gives (4,000-draw values in docs/model.md) +- sampling noise.
    """
    _, _, st = coupling
    lo, hi = joint_limits(P3)
    assert hi[1] > math.pi / 2
    assert st["coupling_bellows_bellows_min"] < 0.02
    assert 0.02 < st["coupling_cross_class_median"] < 0.06
    assert 0.12 < st["coupling_yaw_joint_mean"] < 0.19
    assert 0.17 < st["coupling_pitch_joint_mean"] < 0.24
    # the layout's signature, opposite to the paper's: the pitch row couples more than the yaw
    assert st["coupling_pitch_joint_mean"] > st["coupling_yaw_joint_mean"]


def test_coupling_reading_of_the_joint_joint_median(coupling):
    """The two readings differ by a factor of two here: the paper's 0.535 is matched only with
    the diagonal counted (DESIGN.md); off-diagonal only, the model's median is about 0.27."""
    _, r, st = coupling
    assert st["coupling_joint_joint_median_offdiag"] < 0.6 * st["coupling_joint_joint_median"]
    assert 0.2 < st["coupling_joint_joint_median_offdiag"] < 0.34
    # hand count of the pooled reading: 9 entries per configuration, three of them 1
    jj = r[:, 0::2][:, :, 0::2].reshape(-1)
    assert (jj == 1).double().mean().item() == pytest.approx(1 / 3, abs=1e-12)


# --- holding pressures -----------------------------------------------------------------------
def test_worst_case_holding_pressure(coupling):
    q, _, _ = coupling
    wc = C.worst_case_holding_pressure(P3)
    assert wc["P"] / 1e3 == pytest.approx(158.6, rel=0.005)
    assert wc["bellows"] == 0
    # it is a supremum: no sampled configuration needs more, and L_max on bellows 1 with the
    # arm bent reaches it less gravity
    P = C.holding_pressures(P3, q)
    assert P.max().item() <= wc["P"] * (1 + 1e-12)
    assert C.solve_b_crease(P3) == pytest.approx(P3.b_crease, abs=2e-7)


def test_holding_pressure_at_home_is_gravity():
    """At L_rest with z = 0 the crease is relaxed: P_0 = g m_i / A for the upright arm."""
    P = C.holding_pressures(P3, C.home_configuration(P3))
    m = _carried_mass(P3)
    for i in range(3):
        assert P[i].item() == pytest.approx(P3.g * m[i] / P3.area, rel=1e-10)
    assert kresling.crease_force(P3, torch.tensor(P3.L_rest, dtype=torch.float64),
                                 torch.tensor(0.0, dtype=torch.float64)).abs().item() < 1e-12


def test_holdable_extension():
    """Not a paper figure: the longest extension held within 0.8 P_max.  76.6 mm for the base
    bellows at home with these parameters (the IK caps of later issues run 73 to 78.5 mm)."""
    qh = C.home_configuration(P3)
    L1 = C.max_holdable_extension(P3, qh, 0, 0.8 * P3.P_max)
    assert 0.0760 < L1 < 0.0772
    qq = qh.clone()
    qq[1] = L1
    assert C.holding_pressures(P3, qq)[0].item() == pytest.approx(0.8 * P3.P_max, rel=1e-6)
    # upper bellows carry less and hold longer; bending unloads them further
    L = [C.max_holdable_extension(P3, qh, i, 0.8 * P3.P_max) for i in range(3)]
    assert L[0] < L[1] < L[2]
    qb = qh.clone()
    qb[2] = 1.2
    assert C.max_holdable_extension(P3, qb, 1, 0.8 * P3.P_max) > L[1]


def test_figures_follow_the_parameters():
    """The figures are computed, not stored: perturbing a parameter moves them as physics says."""
    f0 = C.bellows_mode(P3)["freq_hz"]
    f1 = C.bellows_mode(P3.replace(mass_scale=1.2))["freq_hz"]
    assert f1 < f0
    w0 = C.worst_case_holding_pressure(P3)["P"]
    w1 = C.worst_case_holding_pressure(P3.replace(b_crease=P3.b_crease + 1e-4))["P"]
    assert w1 < w0
