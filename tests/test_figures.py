"""scripts/experiments/figures.py: every subcommand's plot from small synthetic inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridrl.eval.metrics import wilson_interval
from hybridrl.plant import forward_kinematics, presets
from scriptload import load_script


@pytest.fixture(scope="module")
def figures():
    return load_script("scripts/experiments/figures.py")


def _written(files):
    assert sorted(Path(f).suffix for f in files) == [".pdf", ".png"]
    for f in files:
        data = Path(f).read_bytes()
        assert len(data) > 1000
        assert data[:4] == (b"\x89PNG" if f.endswith(".png") else b"%PDF")


def test_latency_plot(figures, tmp_path):
    rows = [{"n": n, "key": k, "label": lab, "median_ms": m * n, "p95_ms": 2 * m * n}
            for n in (2, 3) for k, lab, m in (("pid", "PID", 0.05), ("mpc_cached", "MPC cached", 3.0),
                                              ("student_onnx", "student, ONNX Runtime", 0.02))]
    data = {"rows": rows, "control_step_ms": 5.0, "mpc_cadence_ms": 20.0,
            "load_avg_start": [1.0, 1.0, 1.0], "machine": {"cpus": 2}}
    res = figures.plot_latency(data, tmp_path / "lat")
    _written(res["files"])
    assert res["methods"] == ["pid", "mpc_cached", "student_onnx"] and res["ns"] == [2, 3]
    with pytest.raises(ValueError, match="no rows"):
        figures.plot_latency({"rows": []}, tmp_path / "empty")


def test_latency_cli_reads_json(figures, tmp_path):
    data = {"rows": [{"n": 2, "key": "pid", "label": "PID", "median_ms": 0.1, "p95_ms": 0.2}]}
    (tmp_path / "l.json").write_text(json.dumps(data))
    res = figures.main(["figure=latency", f"json={tmp_path / 'l.json'}", f"out={tmp_path / 'cli'}"])
    _written(res["files"])


def test_hold_plot(figures, tmp_path):
    data = {"n": 3, "p_max_kpa": 100.0, "steps": 500, "rows": [
        {"bin_kpa": 30.0, "held": 2, "goals": 2, "peak_excursion_mm": [1.2, 3.0],
         "ring_after_1mm_kick_mm": [1.1, 1.4], "qp_failures": 0},
        {"bin_kpa": 50.0, "held": 1, "goals": 2, "peak_excursion_mm": [4.0, 18.0],
         "ring_after_1mm_kick_mm": [5.0, 12.0], "qp_failures": 0}]}
    res = figures.plot_hold(data, tmp_path / "hold")
    _written(res["files"])
    assert res["bins"] == [30.0, 50.0]
    # the CLI reads the hold test's stdout (its JSON is the last line)
    (tmp_path / "h.json").write_text("| table |\n" + json.dumps(data) + "\n")
    res = figures.main(["figure=hold", f"json={tmp_path / 'h.json'}", f"out={tmp_path / 'h2'}"])
    _written(res["files"])


def test_distill_wilson_intervals(figures, tmp_path):
    stages = [{"label": "BC", "k": 103, "n": 200, "collision": {"k": 14, "n": 200}},
              {"label": "DAgger 1", "k": 120, "n": 200, "collision": 0.0},
              {"label": "given", "rate": 0.5, "low": 0.4, "high": 0.6}]
    res = figures.plot_distill(stages, {"k": 863, "n": 1000, "label": "teacher"}, tmp_path / "d")
    _written(res["files"])
    for got, (k, n) in zip(res["success"][:2], [(103, 200), (120, 200)]):
        lo, hi = wilson_interval(k, n)
        assert got["rate"] == pytest.approx(k / n)
        assert (got["low"], got["high"]) == (lo, hi)
    assert (res["collision"][0]["low"], res["collision"][0]["high"]) == wilson_interval(14, 200)
    assert res["collision"][1]["low"] is None and res["collision"][2] is None
    assert res["success"][2] == {"label": "given", "rate": 0.5, "low": 0.4, "high": 0.6}
    assert (res["teacher"]["low"], res["teacher"]["high"]) == wilson_interval(863, 1000)


def test_distill_from_run_summary(figures, tmp_path):
    ev = lambda k, c, n=500: {"success": {"k": k, "n": n}, "collision": {"k": c, "n": n}}  # noqa: E731
    summary = {"arm": 2, "task": "raw", "best_round": 1,
               "rounds": [{"round": 0, "success": 0.515, "collision": 0.07},
                          {"round": 1, "success": 0.6, "collision": 0.0}],
               "evaluation": {"student_seed1000": ev(279, 12), "student_seed2000": ev(262, 16),
                              "teacher_seed1000": ev(434, 0), "teacher_seed2000": ev(429, 0)}}
    stages, teacher = figures.stages_from_summary(summary, 200)
    assert [s["label"] for s in stages] == ["BC", "DAgger 1", "DAgger 1, final eval"]
    assert (stages[0]["k"], stages[0]["n"], stages[0]["collision"]) == (103, 200, {"k": 14, "n": 200})
    assert (stages[2]["k"], stages[2]["n"], stages[2]["collision"]["k"]) == (541, 1000, 28)
    assert (teacher["k"], teacher["n"]) == (863, 1000)
    with pytest.raises(ValueError, match="not a count"):
        figures.stages_from_summary({"rounds": [{"round": 0, "success": 0.5123, "collision": 0}]}, 200)
    path = tmp_path / "s.run.json"
    path.write_text(json.dumps(summary))
    res = figures.main(["figure=distill", f"summary={path}", "round_episodes=200", "paper_n2=true",
                        f"out={tmp_path / 'cli'}"])
    _written(res["files"])
    lo, hi = wilson_interval(541, 1000)
    assert (res["success"][2]["low"], res["success"][2]["high"]) == (lo, hi)


def test_arm_polyline_ends_at_the_end_effector(figures):
    p = presets(2)
    q = torch.tensor([0.3, p.L_rest + 0.004, -0.4, p.L_max - 0.002], dtype=torch.float64)
    links, bellows = figures.arm_polyline(p, q.numpy())
    assert len(links) == p.n + 1 and len(bellows) == p.n
    np.testing.assert_allclose(links[-1][1], forward_kinematics(p, q).numpy(), atol=1e-12)
    np.testing.assert_allclose(links[0][0], 0.0)
    for i in range(p.n):  # each bellows spans its length L_i and starts where the link ends
        np.testing.assert_allclose(np.linalg.norm(bellows[i][1] - bellows[i][0]), float(q[2 * i + 1]))
        np.testing.assert_allclose(bellows[i][0], links[i][1])


def test_rollout3d(figures, tmp_path):
    p = presets(2)
    calls = []

    def hold_home(obs):  # a constant policy: holding torques 0, P_cmd mid-range
        calls.append(tuple(obs.shape))
        return torch.zeros(obs.shape[0], 2 * p.n)

    traj = figures.rollout(hold_home, p, seed=1000, max_steps=12)
    assert traj["q"].shape == (13, 4) and traj["p_ee"].shape == (13, 3) and traj["steps"] == 12
    assert calls == [(1, 14)] * 12 and traj["outcome"] == "timeout"
    np.testing.assert_allclose(traj["p_ee"], forward_kinematics(p, torch.as_tensor(traj["q"])).numpy(),
                               atol=1e-5)
    res = figures.plot_rollout3d(traj, p, tmp_path / "r3d", snapshots=3)
    _written(res["files"])
    assert res["snapshots"] == [0, 6, 12]


def test_labels_plot_uses_the_aggregate_as_labels_spent(figures, tmp_path):
    rounds = [{"round": 0, "aggregate": 1000, "success": 0.5},
              {"round": 1, "aggregate": 1500, "labelled": 500, "success": 0.8}]
    (tmp_path / "s.json").write_text(json.dumps({"rounds": rounds}))
    res = figures.main(["figure=labels", f"runs=[a={tmp_path / 's.json'}:100]",
                        f"out={tmp_path / 'lab'}"])
    assert res["curves"]["a"] == [{"labels": 1000, "success": 0.5},
                                  {"labels": 1500, "success": 0.8}]
    assert all(Path(f).exists() for f in res["files"])
    with pytest.raises(SystemExit, match="LABEL=PATH:HELDOUT_EPISODES"):
        figures.main(["figure=labels", "runs=[nocolon]", f"out={tmp_path / 'x'}"])


def test_rq6_curves_from_stream_summaries(figures, tmp_path):
    """rq6: one curve per summary, the paper's plateau for a PAPER_RQ6 label, a clean refusal
    for a summary without a learning curve."""
    pts = [{"frames": 0, "success": 0.1}, {"frames": 250_000, "success": 0.3},
           {"frames": 500_000, "success": 0.5}]
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"training": {"curve": pts}}))
    res = figures.main(["figure=rq6", f"runs=['N = 1, full plant={f}','other={f}']",
                        "episodes=100", f"out={tmp_path / 'rq6'}"])
    _written(res["files"])
    assert res["curves"]["N = 1, full plant"]["paper"] == 0.742
    assert res["curves"]["other"]["paper"] is None
    assert [p["success"] for p in res["curves"]["other"]["points"]] == [0.1, 0.3, 0.5]
    g = tmp_path / "nocurve.json"
    g.write_text(json.dumps({"training": {}}))
    with pytest.raises(SystemExit, match="no training.curve"):
        figures.main(["figure=rq6", f"runs=[x={g}]", f"out={tmp_path / 'r2'}"])
