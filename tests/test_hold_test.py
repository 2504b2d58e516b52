from scriptload import load_script


def test_hold_test_runs_tiny(tmp_path):
    mod = load_script("scripts/experiments/hold_test.py")
    out = mod.main(["per_bin=1", "steps=20", f"table={tmp_path / 't.md'}"])
    assert [r["bin_kpa"] for r in out["rows"]] == [30.0, 50.0, 70.0]
    for r in out["rows"]:
        # held: the end effector never left 10 mm of its goal, read from the same peaks; the
        # kicked bellows moves the end effector (a ring of exactly zero would be no kick at all)
        assert r["goals"] == 1 and len(r["peak_excursion_mm"]) == 1
        assert r["held"] == sum(pk < 10.0 for pk in r["peak_excursion_mm"])
        assert all(v > 0.05 for v in r["ring_after_1mm_kick_mm"])
    assert "30 kPa" in (tmp_path / "t.md").read_text()


def test_linear_loops_are_stable_and_the_bellows_mode_is_found():
    import torch

    from hybridrl.plant import presets

    mod = load_script("scripts/experiments/hold_test.py")
    p = presets(2, P_max=100e3)
    q = torch.tensor([0.3, 0.07, 0.6, 0.072], dtype=torch.float64)
    s = mod.summarize_modes(mod.linear_loops(p, q))
    # neutral modes (lam = 1): the Bouc-Wen memory per bellows, and with the valves closed also
    # the trapped air mass per bellows (eq. 4 with mdot = 0 conserves (P + P_atm) V^kappa)
    for loop, neutral in (("open", 2 * p.n), ("ring", p.n), ("mpc", p.n)):
        assert s[f"{loop}_neutral_modes"] == neutral
        assert s[f"{loop}_spectral_radius"] < 1.0
    # the bare bellows mode is lightly damped (damp_L: zeta ~ 2 %) and the inner loop damps it
    assert 0.0 < s["open_bellows_mode_zeta"] < 0.1
    assert s["ring_bellows_mode_zeta"] > s["open_bellows_mode_zeta"]
