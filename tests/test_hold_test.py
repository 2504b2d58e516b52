from scriptload import load_script


def test_hold_test_runs_tiny(tmp_path):
    mod = load_script("scripts/experiments/hold_test.py")
    out = mod.main(["--per-bin", "1", "--steps", "20", "--table", str(tmp_path / "t.md")])
    assert [r["bin_kpa"] for r in out["rows"]] == [30.0, 50.0, 70.0]
    for r in out["rows"]:
        assert r["goals"] == 1 and 0 <= r["held"] <= 1
        assert all(v >= 0 for v in r["ring_after_1mm_kick_mm"])
    assert "30 kPa" in (tmp_path / "t.md").read_text()
