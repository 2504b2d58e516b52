"""hybridrl.fast_policy.FastPolicy: an exported student as one compiled call gives the ONNX
graph's actions (float32 round-off), the same closed loop, and refuses what it does not run."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
pytest.importorskip("numba")


@pytest.mark.parametrize("name", ["n2_dagger_student_small", "n3_widened_student_small"])
def test_fast_policy_acts_as_the_onnx_graph(name):
    from hybridrl.envs import HybridArmEnv
    from hybridrl.fast_policy import FastPolicy
    from hybridrl.plant import presets
    from hybridrl.policy import load_policy

    path = ROOT / "models" / f"{name}.onnx"
    fp, lp = FastPolicy(path), load_policy(path, threads=1)
    env = HybridArmEnv(presets(fp.n), batch_size=32, seed=3, **lp.metadata.get("obs_options", {}))
    td = env.reset()
    for _ in range(30):  # states of real episodes, ReLU patterns of every density
        obs = td["observation"]
        a_onnx = lp(obs)
        a_fast = fp(obs)
        assert a_fast.shape == a_onnx.shape and a_fast.dtype == torch.float32
        assert float((a_fast - a_onnx).abs().max()) < 2e-5
        td["action"] = a_onnx
        td = env.step(td)["next"]
    with pytest.raises(ValueError, match="allowed: "):
        fp.step(np.zeros(fp.obs_dim + 1))


def test_evaluate_fast_true_scores_the_same_closed_loop():
    """evaluate.py fast=true and the ONNX Runtime run settle the same goals (same steps)."""
    def run(*keys):
        out = subprocess.run([sys.executable, "scripts/evaluate.py",
                              "policy=models/n2_dagger_student_small.onnx", "episodes=12",
                              "seed=1000", *keys], cwd=ROOT, capture_output=True, text=True,
                             check=True)
        import json
        return json.loads(out.stdout.strip().splitlines()[-1])
    a, b = run(), run("fast=true")
    assert a["success"]["k"] == b["success"]["k"]
    assert a["mean_steps_to_settle"] == pytest.approx(b["mean_steps_to_settle"])
    assert "fast (numba)" in b["meta"]["kind"]


def test_evaluate_fast_refuses_a_pt2_in_one_line():
    r = subprocess.run([sys.executable, "scripts/evaluate.py",
                        "policy=models/n2_dagger_student_small.pt2", "fast=true", "episodes=2"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "fast=true runs an .onnx export" in r.stderr
