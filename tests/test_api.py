"""The Python API (``hybridrl.train``, ``hybridrl.evaluate``, ``hybridrl.load_policy``), the
README's example run as written, the package's config groups and console commands."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import hybridrl
from hybridrl.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "models" / "n2_dagger_student_small.onnx"


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- api-example -->\s*```python\n(.*?)```\s*<!-- /api-example -->", text,
                  re.S)
    assert m, "README.md has no <!-- api-example --> block"
    return m.group(1)


def test_the_readme_example_runs(tmp_path, monkeypatch, capsys):
    """The README's code, unchanged, in a fresh working directory (models/ reached through a
    link): it trains, exports, scores the export on 20 goals and loads a committed student."""
    (tmp_path / "models").symlink_to(ROOT / "models")
    monkeypatch.chdir(tmp_path)
    exec(compile(_readme_example(), "README.md", "exec"), {})
    out = capsys.readouterr().out.splitlines()
    summary = json.loads((tmp_path / "outputs" / "readme_example" / "summary.json").read_text())
    assert summary["algo"] == "bc" and summary["demos"]["episodes"] == 6
    onnx = Path(summary["export"]["onnx"])
    assert onnx.is_file() and str(onnx) in out
    assert out[-1] == "2 raw"  # the committed N = 2 student's metadata
    rate = eval(out[0])  # the printed dict of success rates
    assert rate == {k: v["success"]["rate"] for k, v in summary["evaluation"].items()}


def test_train_returns_the_run_and_refuses_bad_input(tmp_path):
    with pytest.raises(ConfigError, match="fit.lr"):
        hybridrl.train(["algo=bc", "fit.lr=-1"], run_dir=tmp_path / "never")
    assert not (tmp_path / "never").exists()  # refused before any work
    with pytest.raises(ConfigError, match="algo=nope"):
        hybridrl.train(["algo=nope"])
    run = hybridrl.train(["algo=bc", "teacher=lqr", "labeller.backend=serial", "progress=false",
                          "env.max_steps=30", "budget.demo_episodes=4", "budget.epochs=1",
                          "eval.final=false", "eval.teacher=false"], run_dir=tmp_path / "r")
    assert isinstance(run, hybridrl.RunResult) and run.run_dir == tmp_path / "r"
    assert run.summary == json.loads((tmp_path / "r" / "summary.json").read_text())
    assert run.success == {} and Path(run.export["onnx"]).is_file()


def test_evaluate_matches_the_script_on_the_same_goals(tmp_path):
    """``hybridrl.evaluate`` and ``scripts/evaluate.py`` score the same goals alike."""
    r = hybridrl.evaluate(SMALL, episodes=12, seed=1000, payload=0.1)
    out = tmp_path / "e.json"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), f"policy={SMALL}",
                    "episodes=12", "seed=1000", "payload=0.1", f"out={out}"], check=True,
                   capture_output=True, cwd=ROOT)
    s = json.loads(out.read_text())
    assert r["success"] == s["success"] and r["collision"] == s["collision"]
    assert r["final_distance_mm"] == pytest.approx(s["final_distance_mm"], rel=1e-12)
    assert r["config"]["payload"] == 0.1 and r["success"]["n"] == 12
    with pytest.raises(ConfigError, match="episodes"):
        hybridrl.evaluate(SMALL, episodes=0)
    with pytest.raises(ConfigError, match="no such file"):
        hybridrl.evaluate(tmp_path / "missing.onnx")


def test_load_policy_is_the_policy_modules():
    from hybridrl.policy import load_policy

    assert hybridrl.load_policy is load_policy
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        hybridrl.nope  # noqa: B018


def test_config_groups_ship_in_the_package():
    """conf/ lives in hybridrl/conf (package data, so that a non-editable install has it); the
    checkout's conf/ is a link to it."""
    from hybridrl.pipeline import CONF

    pkg = Path(hybridrl.__file__).parent
    assert CONF == pkg / "conf" and (CONF / "config.yaml").is_file()
    assert (ROOT / "conf").resolve() == CONF.resolve()
    groups = {p.parent.name for p in CONF.glob("*/*.yaml")}
    assert {"algo", "arm", "task", "teacher", "profile"} <= groups
    import tomllib

    py = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert py["tool"]["setuptools"]["package-data"]["hybridrl"] == ["conf/*.yaml",
                                                                     "conf/*/*.yaml"]
    scripts = py["project"]["scripts"]
    assert set(scripts) == {"hybridrl-train", "hybridrl-evaluate", "hybridrl-export",
                            "hybridrl-quantize"}
    import importlib

    for target in scripts.values():
        mod, fn = target.split(":")
        assert callable(getattr(importlib.import_module(mod), fn))


def test_no_script_or_module_changes_sys_path():
    hits = [f"{p.relative_to(ROOT)}:{i}" for d in ("scripts", "hybridrl")
            for p in (ROOT / d).rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines(), 1)
            if re.search(r"sys\.path\.(insert|append)|sys\.path\s*=", line)]
    assert hits == []


def test_evaluate_help_lists_every_key():
    from hybridrl.config import EvaluateConfig
    import dataclasses

    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate.py"), "--help"],
                       capture_output=True, text=True, check=True, cwd=ROOT,
                       env={**os.environ, "HYBRIDRL_DEBUG": ""})
    for f in dataclasses.fields(EvaluateConfig):
        assert re.search(rf"^  {f.name}=", r.stdout, re.M), f.name
    assert "episodes=500" in r.stdout and "an integer >= 1" in r.stdout


def test_train_help_lists_every_key_with_its_default_and_type(capsys):
    """``train.py --help`` (ours, not Hydra's): every key of the composed config for the
    groups given, its default as conf/ sets it and what it allows; nothing created."""
    from hybridrl.cli import train as cli_train
    from hybridrl.config import compose, keys
    from hybridrl.pipeline import CONF

    cli_train.main(["algo=sac_her", "--help"])
    out = capsys.readouterr().out
    cfg = compose(CONF, ["algo=sac_her"])
    for path, _, _ in keys(cfg):
        assert re.search(rf"^  {re.escape(path)}=", out, re.M), path
    assert re.search(r"^  algo.her_ratio=0.8 +a number in \[0, 1\]$", out, re.M), out
    assert "  algo=bc | dagger | sac_finetune | sac_her | td3bc" in out


def test_a_missing_runtime_is_one_line_naming_the_module(monkeypatch):
    """An install without the runtime an export needs: a ConfigError naming the policy and the
    module (evaluate.py prints it as its one line), not an ImportError's traceback."""
    import hybridrl.policy
    from hybridrl.config import ConfigError
    from hybridrl.evaluation import load

    def no_ort(*a, **k):
        raise ModuleNotFoundError("No module named 'onnxruntime'", name="onnxruntime")

    monkeypatch.setattr(hybridrl.policy, "load_policy", no_ort)
    path = str(ROOT / "models" / "n2_dagger_student_small.onnx")
    with pytest.raises(ConfigError, match=r"policy=.*n2_dagger_student_small.onnx.*'onnxruntime'"):
        load({"policy": path, "threads": 1})
