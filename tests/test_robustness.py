"""The robustness sweep (scripts/experiments/robustness.py): the plant is perturbed, the
teacher's model is not, goals are shared, and a tiny run returns well-formed intervals."""

import json
from pathlib import Path

import pytest
import torch

from hybridrl.plant import presets
from hybridrl.plant.dynamics import gravity, mass_matrix
from hybridrl.plant.integrate import step
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.teachers.goal_teacher import make_teacher_policy
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]
STUDENT = ROOT / "models" / "n2_dagger_student.pt2"


def _load():
    return load_script("scripts/experiments/robustness.py")


rob = _load()


def _q(p):
    q = torch.tensor([0.3, 0.085, -0.4, 0.09], dtype=torch.float64)[: p.nq]
    q[1::2] = q[1::2].clamp(p.L_min + 1e-3, p.L_max - 1e-3)
    return q


def test_conditions_parse_and_reject():
    assert rob.parse_condition("nominal") == ("nominal", None)
    assert rob.parse_condition("mass1.4") == ("mass_scale", 1.4)
    assert rob.parse_condition("payload0.25") == ("payload", 0.25)
    assert rob.parse_conditions("none") == []
    for bad in ("mass", "heavy1.2", "payload-0.1", "mass0"):
        with pytest.raises(ValueError):
            rob.parse_condition(bad)


def test_mass_condition_scales_the_plant_only():
    p = presets(2)
    q = _q(p)
    plant = rob.plant_for(p, "mass1.2")
    assert plant.mass_scale == pytest.approx(1.2) and p.mass_scale == 1.0
    # every mass and inertia x 1.2 -> M(q) and G(q) x 1.2 exactly
    assert torch.allclose(mass_matrix(plant, q), 1.2 * mass_matrix(p, q), rtol=1e-10, atol=1e-12)
    assert torch.allclose(gravity(plant, q), 1.2 * gravity(p, q), rtol=1e-10, atol=1e-12)
    teacher = make_teacher_policy(p, rob.teacher_config(["estimator=true"]), "raw")
    assert teacher.p.mass_scale == 1.0 and teacher.controller.p.mass_scale == 1.0
    assert teacher.p.payload == 0.0 and teacher.controller.p.payload == 0.0


def test_payload_increases_gravity_load_and_the_nominal_hold_sags():
    p = presets(2)
    q = _q(p)
    plant = rob.plant_for(p, "payload0.25")
    assert plant.payload == pytest.approx(0.25) and p.payload == 0.0
    G0, G1 = gravity(p, q), gravity(plant, q)
    dG = G1 - G0
    assert dG.abs().max() > 0.01  # N m / N: 0.25 kg is felt
    assert (G1.abs() >= G0.abs() - 1e-12).all() and (G1.abs() > G0.abs() + 1e-3).any()
    # the nominal holding input holds the nominal plant but not the loaded one
    x0, u0 = equilibrium_state(p, q)
    x_nom, x_pay = x0.clone(), x0.clone()
    for _ in range(20):
        x_nom, x_pay = step(p, x_nom, u0), step(plant, x_pay, u0)
    drift_nom = (x_nom - x0)[0::6].abs().max()
    drift_pay = (x_pay - x0).unflatten(-1, (p.n, 6))[:, [0, 2]].abs().max()
    assert drift_nom < 1e-6 and drift_pay > 1e-4


def test_teacher_config_reads_yaml_and_checks_keys():
    cfg = rob.teacher_config(["ik_starts=yaw", "estimator=true", "gate_radius=0.02"])
    assert cfg["name"] == "mpc" and cfg["estimator"] is True and cfg["gate_radius"] == 0.02
    assert "supported_n" not in cfg and cfg["ik_starts"] == "yaw"
    with pytest.raises(ValueError, match="teacher.horizn: unknown key"):
        rob.teacher_config(["horizn=10"])
    # the paper's MPC (no disturbance observer) for comparison runs
    assert rob.teacher_config(["observer=false"])["observer"] is False


@pytest.mark.skipif(not STUDENT.exists(), reason="no exported N=2 student")
def test_tiny_sweep_well_formed(tmp_path):
    out = tmp_path / "rob.json"
    res = rob.main([f"policy={STUDENT}", "arm=n2", "episodes=4", "seeds=[1000]",
                    "conditions=[nominal,payload0.25]", "estimator_conditions=[payload0.25]",
                    "max_steps=40", f"out={out}", "plot=true", f"plot_stem={tmp_path / 'fig'}"])
    saved = json.loads(out.read_text())
    assert saved["results"].keys() == {"student", "teacher", "teacher_estimator"}
    assert set(saved["results"]["teacher_estimator"]) == {"payload0.25"}
    assert saved["same_goals_across_policies"] is True
    for name, by_cond in res["results"].items():
        for cond, v in by_cond.items():
            for key in ("success", "collision", "divergence"):
                r = v["pooled"][key]
                assert r["n"] == 4 and 0 <= r["k"] <= 4
                assert r["rate"] == pytest.approx(r["k"] / 4)
                assert 0.0 <= r["low"] <= r["rate"] <= r["high"] <= 1.0
                assert r["high"] - r["low"] > 0.3  # 4 episodes: a wide interval
            # one seed: the pooled figures are that seed's, from the same episodes (in mm)
            fd, fd1 = v["pooled"]["final_distance_mm"], v["per_seed"]["1000"]["final_distance_mm"]
            assert fd == pytest.approx(fd1, rel=1e-9)
            miss = v["pooled"]["miss_final_distance_mm"]
            n_miss = 4 - v["pooled"]["success"]["k"]
            assert (miss is None) == (n_miss == 0) and (miss is None or miss["n"] == n_miss)
    assert (tmp_path / "fig.png").stat().st_size > 1000
    assert (tmp_path / "fig.pdf").stat().st_size > 1000
    # a supplementary run (another estimator gate) is stored inside the main file
    rob.main([f"policy={STUDENT}", "arm=n2", "episodes=2", "seeds=[1000]", "conditions=[]",
              "estimator_conditions=[payload0.25]", "estimator_cfg=[gate_radius=0.06]",
              "max_steps=20", f"append_to={out}", "note=gate 0.06 m"])
    saved2 = json.loads(out.read_text())
    assert saved2["results"] == saved["results"]
    sup = saved2["supplementary"][0]
    assert sup["label"] == "gate 0.06 m" and sup["teacher_estimator_cfg"]["gate_radius"] == 0.06
    assert sup["teacher_estimator_cfg"]["estimator"] is True
    assert sup["results"]["teacher_estimator"]["payload0.25"]["pooled"]["episodes"] == 2
    assert "gate 0.06 m" in saved2["table_md"]
    # teacher_from: only the student is re-run, the teacher rows are carried over verbatim
    out3 = tmp_path / "rob3.json"
    rob.main([f"policy={STUDENT}", "arm=n2", "episodes=4", "seeds=[1000]",
              "conditions=[nominal,payload0.25]", "max_steps=40", f"teacher_from={out}",
              f"out={out3}"])
    saved3 = json.loads(out3.read_text())
    assert saved3["results"]["teacher"] == saved2["results"]["teacher"]
    assert saved3["results"]["student"]["nominal"]["pooled"]["success"] == \
        saved["results"]["student"]["nominal"]["pooled"]["success"]
    with pytest.raises(ValueError, match="does not match"):
        rob.main([f"policy={STUDENT}", "arm=n2", "episodes=3", "seeds=[1000]",
                  "conditions=[nominal]", "max_steps=40", f"teacher_from={out}"])
