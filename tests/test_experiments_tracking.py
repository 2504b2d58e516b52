"""Tracking benchmarks, perturbations, the closed-loop runner and the RQ1/RQ3/RQ4 scripts."""

import json

import pytest
import torch

from hybridrl.plant import presets
from hybridrl.plant.dynamics import split_state
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.files import write_markdown_section
from hybridrl.teachers.benchmarks import make_benchmark_controller
from hybridrl.teachers.closedloop import run_closed_loop, tracking_metrics
from hybridrl.teachers.perturb import perturbed
from hybridrl.teachers.references import check_feasible, home, reference, waypoints
from scriptload import load_script

P3 = presets(3)


@pytest.mark.parametrize("name,T,legs", [("single_target", 500, 1), ("five_leg", 1500, 5)])
def test_benchmarks_are_feasible(name, T, legs):
    q_d = reference(P3, name)
    assert q_d.shape == (T, 6) and waypoints(P3, name).shape[0] == legs
    rep = check_feasible(P3, q_d)
    assert rep["joint_limits"] and rep["length_box"] and rep["holdable"]
    assert rep["colliding_points"] == 0
    # starts next to home, ends on the last waypoint
    assert (q_d[0] - home(P3)).abs().max() < 0.05
    assert torch.equal(q_d[-1], waypoints(P3, name)[-1])


def test_five_leg_has_sign_reversals_and_near_limit_legs():
    w = waypoints(P3, "five_leg")
    pitch_lim = check_feasible(P3, reference(P3, "five_leg"))["pitch_limit"]
    assert w[:, 2].abs().max() > pitch_lim - 0.1  # pitch within 0.1 rad of its limit
    signs = torch.sign(w[:4, 0::2])
    assert torch.all(signs[1] == -signs[0]) and torch.all(signs[3] == -signs[2])


def test_perturbed():
    assert perturbed(P3, "mass_scale", 1.4).mass_scale == pytest.approx(1.4)
    assert perturbed(P3, "payload", 0.25).payload == 0.25
    assert perturbed(P3, "nominal") is P3
    with pytest.raises(ValueError, match="allowed"):
        perturbed(P3, "wind", 1.0)
    with pytest.raises(ValueError):
        perturbed(P3, "payload", -1.0)


def test_ideal_loop_sets_pressure_and_counts_collisions():
    x0, _ = equilibrium_state(P3, home(P3).unsqueeze(0))
    q_d = reference(P3, "single_target")
    res = {}
    for loop in ("modeled", "ideal"):
        out = run_closed_loop(make_benchmark_controller("lqr", P3, pressure_loop=loop), P3, x0, q_d, 30)
        assert out["x"].shape == (31, 1, 18) and out["P_cmd"].shape == (30, 1, 3)
        res[loop] = tracking_metrics(P3, out)["rms_P_err"].max().item()
    assert res["ideal"] < 0.5 * res["modeled"]
    # a reference driven into the pitch joint's touching angle collides and is counted
    bad = home(P3).clone()
    bad[2] = 2.2
    out = run_closed_loop(make_benchmark_controller("lqr", P3), P3, x0, bad.expand(120, -1), 120)
    assert out["colliding_steps"][0] > 0


def test_write_markdown_section(tmp_path):
    f = tmp_path / "r.md"
    write_markdown_section(f, "a", "one", title="T")
    write_markdown_section(f, "b", "two")
    write_markdown_section(f, "a", "three")
    s = f.read_text()
    assert s.startswith("# T") and "three" in s and "one" not in s and "two" in s


def _load(name):
    return load_script(f"scripts/experiments/{name}.py")


@pytest.mark.parametrize("script,section", [("rq1_pressure_loop", "rq1"), ("rq3_tracking", "rq3"),
                                            ("rq4_hysteresis", "rq4")])
def test_script_quick(script, section, tmp_path, capsys):
    out_md = tmp_path / "t.md"
    args = ["quick=true", f"out={out_md}"] + (["mpc=false"] if script != "rq1_pressure_loop" else [])
    _load(script).main(args)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    js = json.loads(last)
    assert js["quick"] is True and js["out"] == str(out_md)
    text = out_md.read_text()
    assert f"<!-- {section}:begin -->" in text and "|---" in text
