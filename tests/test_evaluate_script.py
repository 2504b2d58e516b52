"""scripts/evaluate.py end to end on a tiny budget: the teacher and an exported student."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hybridrl.envs import HybridArmEnv
from hybridrl.policy import StudentActor, export
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]


def _main():
    return load_script("scripts/evaluate.py", "evaluate_script").main


def test_evaluate_teacher_tiny():
    out = _main()(["policy=teacher", "teacher_name=lqr", "arm=n2", "episodes=2", "seed=1000"])
    assert out["episodes"] == 2 and out["arm"] == "n2"
    assert 0.0 <= out["success"]["rate"] <= 1.0
    assert out["success"]["low"] <= out["success"]["rate"] <= out["success"]["high"]


def test_evaluate_exported_student_both_formats(tmp_path):
    env = HybridArmEnv(2, batch_size=1)
    actor = StudentActor(env.obs_dim, 2, widths=(16, 16))
    # a constant policy (zero head): both formats then act identically to the last bit, so the
    # closed loops must agree exactly (a random network's rollouts are chaotic under round-off)
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.zero_()
    files = export(actor, tmp_path / "student", {"N": 2, "task": "raw",
                                                  "obs_options": {"obs_pressure": False,
                                                                  "obs_sincos": False}})
    res = {}
    for kind in ("pt2", "onnx"):
        res[kind] = _main()([f"policy={files[kind]}", "episodes=2", "seed=2000"])
        assert res[kind]["meta"]["N"] == 2
    # both files are the same network: same outcomes on the same goals
    assert res["pt2"]["success"] == res["onnx"]["success"]
    assert abs(res["pt2"]["final_distance_mm"]["median"]
               - res["onnx"]["final_distance_mm"]["median"]) < 1e-6


def test_evaluate_bad_keys_fail_with_the_key_named():
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "polcy=teacher"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "polcy" in r.stderr
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "task=wide"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "task='wide'" in r.stderr


def test_action_gap_is_zero_for_the_teacher_itself_and_not_for_a_student(tmp_path):
    """The diagnostic's action gap: the LQR teacher (no held commands) matches its own fresh
    labels exactly; a constant student does not."""
    out = _main()(["policy=teacher", "teacher_name=lqr", "arm=n2", "episodes=3", "seed=1000",
                   "diagnose=true", "action_gap=true"])
    gap = out["diagnostic"]["action_gap"]
    vals = [v for v in gap.values() if v == v]  # the outcome classes present (nan: none)
    assert vals and max(vals) < 1e-6
    env = HybridArmEnv(2, batch_size=1)
    actor = StudentActor(env.obs_dim, 2, widths=(8,))
    with torch.no_grad():
        actor.head.weight.zero_()
        actor.head.bias.zero_()
    files = export(actor, tmp_path / "student", {"N": 2, "task": "raw"})
    out = _main()([f"policy={files['pt2']}", "episodes=3", "seed=1000", "diagnose=true",
                   "action_gap=true", "teacher_name=lqr"])
    assert out["diagnostic"]["action_gap"]["failures"] > 0.01
    with pytest.raises(SystemExit, match="diagnose"):
        _main()(["policy=teacher", "teacher_name=lqr", "episodes=1", "action_gap=true"])
