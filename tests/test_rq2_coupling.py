"""RQ2: normalized inertial coupling, the Coriolis share of control authority, and the script."""

import json
import math

import pytest
import torch

from hybridrl.plant import calibration as C
from hybridrl.plant import coupling as K
from hybridrl.plant import presets
from hybridrl.plant.dynamics import coriolis, mass_matrix
from hybridrl.plant.kinematics import collision_report, joint_limits
from scriptload import load_script

P3, P2 = presets(3), presets(2)


def _configs(p, n=200, seed=0):
    return C.sample_configurations(p, n, torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("p", [P3, P2], ids=["N3", "N2"])
def test_normalized_coupling_is_in_unit_interval_with_unit_diagonal(p):
    q = _configs(p)
    r = C.normalized_mass_matrix(p, q)
    assert r.shape == (200, p.nq, p.nq)
    assert torch.equal(torch.diagonal(r, dim1=-2, dim2=-1), torch.ones(200, p.nq, dtype=r.dtype))
    assert (r >= 0).all() and (r <= 1 + 1e-12).all()  # Cauchy-Schwarz on the SPD M(q)
    assert torch.allclose(r, r.transpose(-1, -2))
    # the definition, entry by entry, on one configuration
    M = mass_matrix(p, q[7])
    i, j = 1, 3
    assert r[7, i, j].item() == pytest.approx(abs(M[i, j].item()) / math.sqrt(M[i, i] * M[j, j]))


def test_sampled_configurations_are_collision_free_and_inside_the_box():
    q = _configs(P3, 500)
    adj, non = collision_report(P3, q)
    assert not (adj | non).any()
    lo, hi = joint_limits(P3)
    th, L = q[:, 0::2], q[:, 1::2]
    assert (th >= torch.tensor(lo, dtype=q.dtype)).all() and (th <= torch.tensor(hi, dtype=q.dtype)).all()
    assert (L >= P3.L_min).all() and (L <= P3.L_max).all()
    # the check is not vacuous: past the touching angle of the pitch joint the report flags it
    bad = q.clone()
    bad[:, 2] = lo[1] - 0.05
    assert collision_report(P3, bad)[0].all()


def test_block_entries_and_row_means():
    r = C.normalized_mass_matrix(P3, _configs(P3, 50))
    jj = K.block_entries(P3, r, "joint_joint")
    bb = K.block_entries(P3, r, "bellows_bellows")
    xc = K.block_entries(P3, r, "cross_class")
    assert jj.shape == (50, 3) and bb.shape == (50, 3) and xc.shape == (50, 9)
    assert torch.equal(jj[:, 0], r[:, 0, 2]) and torch.equal(bb[:, 2], r[:, 3, 5])
    assert torch.equal(xc[:, 1], r[:, 0, 3])  # (theta_1, L_2)
    # bellows-bellows: r(L_2, L_3) = sqrt(m_3 / m_2) is posture-independent (docs/model.md)
    assert bb[:, 2].std() < 1e-9
    m = K.dof_row_means(r)
    assert m.shape == (50, 6)
    assert torch.allclose(m[:, 0], (r[:, 0].sum(-1) - 1) / 5)
    st = C.coupling_stats(P3, r)  # the per-joint means the calibration reports are the same
    assert st["coupling_joint_row_means"][1] == pytest.approx(m[:, 2].mean().item())
    with pytest.raises(ValueError, match="allowed"):
        K.block_entries(P3, r, "yaw_pitch")


def test_coriolis_share_vanishes_at_rest_and_is_quadratic_in_speed():
    q = _configs(P3, 64)
    qd = torch.randn(64, P3.nq, dtype=q.dtype, generator=torch.Generator().manual_seed(1))
    qd[:, 1::2] *= 0.01  # m/s on the bellows
    s0 = K.coriolis_share(P3, q, torch.zeros_like(qd))
    assert torch.equal(s0, torch.zeros_like(s0))
    s1 = K.coriolis_share(P3, q, qd)
    assert (s1 > 0).any()
    for k in (0.5, 3.0):
        assert torch.allclose(K.coriolis_share(P3, q, k * qd), k * k * s1, rtol=1e-9, atol=1e-15)
    # share = |C q'| / authority, authority = tau_max on joints, A P_max on bellows
    auth = K.control_authority(P3)
    assert auth.tolist() == [P3.tau_max, P3.area * P3.P_max] * 3
    assert torch.allclose(s1 * auth, coriolis(P3, q, qd).abs())
    # a velocity [2N] broadcasts against configurations [S, 2N]
    assert torch.allclose(K.coriolis_share(P3, q, qd[0]), K.coriolis_share(P3, q, qd[:1].expand(64, -1)))


def test_script_small_run(tmp_path):
    mod = load_script("scripts/experiments/rq2_coupling.py", "rq2")
    js, fig = tmp_path / "r.json", tmp_path / "fig"
    out = mod.main(["arms=[n3,n2]", "configs=120", f"out={js}", f"figure={fig}"])
    d = json.loads(js.read_text())
    assert d["configs"] == 120 and d["n"] == [3, 2] and d["paper"]["coriolis_share_pct"] == 0.118
    assert (tmp_path / "fig.png").stat().st_size > 10_000 and (tmp_path / "fig.pdf").exists()
    a3 = d["arms"]["3"]
    assert a3["sampling"]["colliding_in_sample"] == 0
    assert a3["check_normalized_in_0_1"] and a3["check_diagonal_is_1"]
    assert a3["check_coriolis_at_rest_max"] == 0.0 and a3["check_coriolis_quadratic_rel_err"] < 1e-9
    b = a3["blocks"]["bellows_bellows"]
    assert 0 <= b["min"] <= b["median"] <= b["max"] <= 1
    assert b["median"] <= b["median_diag_counted"]
    c = a3["coriolis"]
    # the five-leg's fastest leg is faster than the single-target ramp, so its share is larger
    assert c["five_leg_fastest_leg"]["worst_dof_median_pct"] > c["single_target_ramp"]["worst_dof_median_pct"] > 0
    assert out["arms"]["2"]["n"] == 2
