"""The N = 3 campaign driver: its steps, their order, and the hard-region step taking its region
from the diagnostic (never by hand)."""

import json

from scriptload import load_script


def _load():
    return load_script("scripts/experiments/n3_campaign.py")


def test_campaign_steps_and_diagnosed_region(tmp_path):
    camp = _load()
    names = [n for n, _, _ in camp.steps(tmp_path, "small", [])]
    assert names[0].startswith("narrow BC") and names[2].startswith("widened")
    assert names.index("diagnostic of the widened student") < \
        names.index("hard-region rounds (region from the diagnostic)")
    hard = [c for n, _, c in camp.steps(tmp_path, "small", []) if n.startswith("hard")][0]
    assert "algo.hard_region=null" in hard  # no diagnostic yet
    (tmp_path / "widened_diagnostic.json").write_text(json.dumps(
        {"diagnostic": {"failing_region": {"reach_max": 0.317, "combine": "any"}}}))
    cmds = {n: c for n, _, c in camp.steps(tmp_path, "small", ["labeller.backend=ray"])}
    hard = cmds["hard-region rounds (region from the diagnostic)"]
    assert "algo.hard_region={reach_max:0.317,combine:any}" in hard
    assert f"algo.dataset_in={tmp_path / 'widened' / 'aggregate'}".replace(
        "widened/aggregate", "widened/data/aggregate") in hard
    assert hard[-1] == "labeller.backend=ray"
    assert "budget.demo_episodes=3400" in [c for n, _, c in camp.steps(tmp_path, "paper", [])][0]
    hist = cmds["estimator teacher distilled into history students"]
    assert f"teacher_from={tmp_path / 'robustness_n3.json'}" in hist
    assert hist[-1] == 'train=["labeller.backend=ray"]'
    assert names.index("robustness of the final student") < \
        names.index("estimator teacher distilled into history students")
