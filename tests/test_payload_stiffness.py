"""scripts/experiments/payload_stiffness.py: the paper's MPC's pitch stiffness and the sag it
leaves under a tip payload (the linear part only, on a few goals)."""

import pytest
from scriptload import load_script


def test_pitch_stiffness_is_soft_and_predicts_the_sag(tmp_path):
    mod = load_script("scripts/experiments/payload_stiffness.py")
    out = mod.main(["arm=n2", "goals=6", "episodes=0", f"out={tmp_path / 's.json'}"])
    lin = out["linear"]
    assert lin["goals_canonical"] >= 4
    K = lin["K_pitch_Nm_per_rad"]
    # the DARE gain at Ts = 20 ms with the paper's weights: a few N m/rad, well below the
    # sqrt(Q_theta / R_tau) = 10 N m/rad of a continuous design with the same weights
    from hybridrl.plant import presets
    from hybridrl.teachers.mpc import TwoTimescaleMPC

    c = TwoTimescaleMPC(presets(2))
    w = lin["weights"]
    assert (w["Q_theta"], w["R_tau"]) == (float(c.Q[0, 0]), float(c.R[0, 0]))
    K_c = lin["K_continuous_same_weights_Nm_per_rad"]
    assert K_c == pytest.approx((w["Q_theta"] / w["R_tau"]) ** 0.5, rel=1e-12)
    assert 0.5 < K["min"] <= K["max"] < 0.5 * K_c
    # the tip load stays far below the torque bound: the sag is stiffness, not saturation
    assert lin["dG_pitch_Nm"]["max"] < 0.2 * lin["tau_max_Nm"]
    # the static offset is about the load over the stiffness (offset * K / dG near 1; gravity's
    # own negative stiffness and the coupled gain move it on single goals)
    assert 0.8 < lin["offset_over_dG_div_K"]["median"] < 1.4
    assert lin["static_offset_pitch_rad"]["max"] > 0.05
    assert (tmp_path / "s.json").exists()
