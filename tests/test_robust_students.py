"""scripts/experiments/robust_students.py: conditions become evaluate.py's own keys, a small
run scores a file through evaluate.py's parse / build, and the table marks a robust policy below
issue 21's goal."""

import json
from pathlib import Path

import pytest

from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]
rs = load_script("scripts/experiments/robust_students.py")
ev = load_script("scripts/evaluate.py", "evaluate")


def test_every_default_condition_is_keys_evaluate_accepts():
    assert rs.condition_keys("nominal") == []
    assert rs.condition_keys("payload0.25+mass1.4") == ["payload=0.25", "mass_scale=1.4"]
    assert rs.condition_keys("payload0.25@100") == ["payload=0.25", "payload_step=100"]
    assert rs.condition_keys("payload0.25+noise1") == ["payload=0.25", "sensor_noise=1"]
    student = str(ROOT / "models" / "n2_dagger_student_small.onnx")
    for c in rs.DEFAULT_CONDITIONS.split(","):
        cfg = ev.parse([f"policy={student}", *rs.condition_keys(c)])
        assert cfg["payload"] >= 0 and cfg["mass_scale"] > 0
    with pytest.raises(ValueError, match="payload0.25#3"):
        rs.condition_keys("payload0.25#3")


def test_the_teacher_is_a_policy_spec_and_skips_the_sensor_noise_conditions():
    keys = rs.policy_keys("teacher:n2:raw")
    assert keys == ["policy=teacher", "arm=n2", "task=raw"]
    cfg = ev.parse([*keys, *rs.condition_keys("payload0.25+mass1.4")])
    assert cfg["policy"] == "teacher" and cfg["payload"] == 0.25
    for bad in ("teacher:n2", "teacher-n2-raw", "models/no_such_file.onnx"):
        with pytest.raises(ValueError, match="policies"):
            rs.policy_keys(bad)
    assert not rs.applies("teacher:n2:raw", "payload0.25+noise1")  # the teacher reads the plant
    assert rs.applies("teacher:n2:raw", "payload0.25@100")
    assert rs.applies("models/n2_robust_student.onnx", "payload0.25+noise1")


def test_a_small_run_scores_the_file_and_the_table_marks_a_miss(tmp_path):
    student = str(ROOT / "models" / "n2_dagger_student_small.onnx")
    out = tmp_path / "rs.json"
    rs.main([f"policies=[{student}]", "conditions=[nominal,payload0.25]", "seeds=[1000]",
             "episodes=6", "jobs=1", f"out={out}"])
    data = json.loads(out.read_text())
    assert [(r["condition"], r["seed"]) for r in data["runs"]] == [("nominal", 1000),
                                                                   ("payload0.25", 1000)]
    r = data["runs"][1]
    assert r["command"].endswith("payload=0.25") and r["episodes"] == 6
    assert len(r["miss_final_dist_mm"]) == 6 - r["success"]["k"]
    # the same run again skips what the file holds (resumable)
    rs.main([f"policies=[{student}]", "conditions=[nominal,payload0.25]", "seeds=[1000]",
             "episodes=6", "jobs=1", f"out={out}"])
    assert len(json.loads(out.read_text())["runs"]) == 2
    # relabelled as a robust policy, a success under the goal is marked
    for r in data["runs"]:
        r["policy"] = "robust_x.onnx"
        r["success"] = {**r["success"], "k": 3, "rate": 0.5}
    text = rs.table(data)
    assert "| nominal | >= 99 %, 0 coll. | **missed:** 50.0 %" in text
    # the figure of the saved run: one panel, written beside the JSON by default
    data["runs"].append({**data["runs"][0], "policy": "teacher:n2:raw"})
    fig_json = tmp_path / "fig_runs.json"
    fig_json.write_text(json.dumps(data))
    rs.main([f"plot=[{fig_json}]"])
    for suffix in (".png", ".pdf"):
        assert (tmp_path / f"fig_runs{suffix}").stat().st_size > 1000
    assert rs.policies(data["runs"]) == ["robust_x.onnx", "teacher:n2:raw"]  # teacher last

