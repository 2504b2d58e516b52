"""scripts/train.py: the command line (a real run with the LQR teacher; a bad config fails at
start naming the key), config validation, and resume after an interruption at a DAgger round
boundary giving the same aggregate as an uninterrupted run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from test_algos import TINY, StandInAPI, config, run, train

ROOT = Path(__file__).resolve().parent.parent
torch.set_num_threads(1)


def _cli(args, tmp):
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "train.py"), *args,
                           f"hydra.run.dir={tmp}/hydra"], capture_output=True, text=True,
                          cwd=tmp, timeout=300)


def test_cli_runs_with_the_lqr_teacher_and_prints_json_last(tmp_path):
    from hybridrl.policy import load_policy

    rd = tmp_path / "run"
    r = _cli(["algo=bc", f"run_dir={rd}", "teacher=lqr", "labeller.backend=serial",
              "progress=false", "eval.teacher=false", "env.max_steps=25",
              "budget.demo_episodes=3", "budget.rollout_batch=3", "budget.epochs=1",
              "budget.eval_episodes=2", "student.widths=[16]", "algo.demo_keep=all"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["algo"] == "bc" and summary["teacher"] == "lqr"
    assert summary["demos"]["episodes"] == 3
    assert (rd / "checkpoints" / "bc.pt").exists() and (rd / "config.yaml").exists()
    assert list((rd / "tb").glob("events.out.tfevents.*"))
    pol = load_policy(summary["export"]["onnx"])
    assert pol.metadata["teacher"] == "lqr" and pol.metadata["N"] == 2
    assert pol(torch.zeros(1, 14)).shape == (1, 4)


def test_cli_unknown_algo_fails_naming_the_key(tmp_path):
    r = _cli(["algo=nope"], tmp_path)
    assert r.returncode != 0
    assert "algo" in r.stderr and "nope" in r.stderr


@pytest.mark.parametrize("override,key", [
    (["student.widths=[256,0]"], "student.widths"),
    (["student.widths=[]"], "student.widths"),
    (["arm=n3", "teacher.supported_n=[1,2]"], "arm.n"),
    (["algo.name=ppo"], "algo.name"),
    (["fit.select=loss"], "fit.select"),
    (["task.sampler=ring"], "task.sampler"),
    (["labeller.backend=mpi"], "labeller.backend"),
    (["budget.demo_episodes=0"], "budget.demo_episodes"),
    (["resume=true"], "run_dir"),
])
def test_bad_configs_fail_at_start_naming_the_key(override, key):
    cfg = config(TINY + override)
    with pytest.raises(train.ConfigError, match=key.replace(".", r"\.")):
        train.validate(cfg)


def test_good_config_validates_and_profiles_differ():
    train.validate(config([]))
    paper, default = config(["profile=paper"])["budget"], config([])["budget"]
    assert paper["dagger_episodes"] == 1000 and paper["epochs"] == 100
    assert paper["eval_seeds"] == [1000, 2000] and paper["eval_episodes"] == 500
    assert default["dagger_rounds"] == 1 and default["demo_episodes"] < paper["demo_episodes"]
    assert config(["arm=n3"])["student"]["widths"] == [1024, 1024, 1024]


def test_resume_at_a_round_boundary_gives_the_same_aggregate(tmp_path, monkeypatch):
    from hybridrl.algos import dagger
    from hybridrl.data import load_dataset

    ov = ["algo=dagger", "algo.demo_keep=all", "budget.dagger_rounds=2",
          "algo.stop_on_plateau=false", "budget.demo_episodes=4", "budget.rollout_batch=4",
          "budget.dagger_episodes=3", "env.max_steps=20", "student.widths=[16]",
          "eval.final=false", "eval.export=false", "budget.label_stride=2"]
    full, d_full = run(tmp_path, "full", ov)
    real = dagger.collect_round

    def interrupted(cfg, ctx, actor, k, offset):
        if k == 2:
            raise KeyboardInterrupt("simulated interruption after round 1")
        return real(cfg, ctx, actor, k, offset)

    monkeypatch.setattr(dagger, "collect_round", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path, "resumed", ov)
    state = json.loads((tmp_path / "resumed" / "dagger_state.json").read_text())
    assert state["completed"] == 1
    monkeypatch.setattr(dagger, "collect_round", real)
    cfg = config(TINY + ov + ["resume=true"])
    cfg["run_dir"] = str(tmp_path / "resumed")
    res = train.run_pipeline(cfg, tmp_path / "resumed", teacher_api=StandInAPI)
    a = load_dataset(d_full / "data" / "aggregate")
    b = load_dataset(tmp_path / "resumed" / "data" / "aggregate")
    assert a.batch_size == b.batch_size
    assert (a == b).all()
    assert [r["aggregate"] for r in res["rounds"]] == [r["aggregate"] for r in full["rounds"]]
    assert [r["round"] for r in res["rounds"]] == [0, 1, 2]  # round 1 not repeated
    for r in res["rounds"][1:]:  # every 2nd state labelled: fewer requests than visits
        assert r["label_stride"] == 2 and r["visited"] // 2 <= r["requested"] < r["visited"]
    # a changed config cannot resume the run
    bad = config(TINY + ov + ["resume=true", "fit.lr=0.5"])
    bad["run_dir"] = str(tmp_path / "resumed")
    with pytest.raises(train.ConfigError, match=r"fit\.lr \(run: .*, now: 0\.5\)"):
        train.run_pipeline(bad, tmp_path / "resumed", teacher_api=StandInAPI)


def test_human_summary_pools_seeds_with_an_interval():
    from hybridrl.eval.metrics import rate

    ev = {"student_seed1000": {"success": rate(90, 100), "collision": rate(1, 100)},
          "student_seed2000": {"success": rate(80, 100), "collision": rate(0, 100)}}
    text = train.human_summary({"algo": "dagger", "arm": 2, "task": "raw", "profile": "default",
                                "seed": 0, "evaluation": ev, "wall_seconds": 125.0,
                                "export": {"onnx": "e/student.onnx", "pt2": "e/student.pt2",
                                           "json": "e/student.json"}, "run_dir": "r"})
    lo, hi = rate(170, 200)["low"], rate(170, 200)["high"]
    assert f"settled 85.0 % [{100 * lo:.1f}, {100 * hi:.1f}] on 200 goals" in text
    assert "collisions 1 of 200" in text and "2 min 5 s" in text and "e/student.onnx" in text
    assert "teacher" not in text
    # the next steps name this run's files
    assert "python scripts/evaluate.py policy=e/student.onnx episodes=500 seed=1000" in text
    assert "tensorboard --logdir r/tb" in text


def test_human_summary_plots_a_distillation_run(tmp_path):
    """The printed plot command runs on the run directory it names."""
    import shlex
    import subprocess
    import sys

    rd = tmp_path / "run"
    rd.mkdir()
    summary = json.loads((ROOT / "models" / "n2_dagger_student.run.json").read_text())
    (rd / "summary.json").write_text(json.dumps(summary))
    (rd / "config.yaml").write_text((ROOT / "models" / "n2_dagger_student.config.yaml").read_text())
    summary["run_dir"] = str(rd)
    text = train.human_summary(summary)
    cmd = next(line.split("#")[0] for line in text.splitlines() if "figures.py figure=distill" in line)
    argv = shlex.split(cmd)
    argv[0] = sys.executable
    subprocess.run(argv, cwd=ROOT, check=True, capture_output=True)
    assert (rd / "figures" / "distill.png").stat().st_size > 1000


def _strings(o):
    if isinstance(o, dict):
        for v in o.values():
            yield from _strings(v)
    elif isinstance(o, list):
        for v in o:
            yield from _strings(v)
    elif isinstance(o, str):
        yield o


def test_the_saved_config_holds_no_absolute_path(tmp_path):
    """run_dir/config.yaml (the file copied beside a committed export as
    models/<name>.config.yaml) names every path relative to the repository: given absolute
    (run_dir, algo.dataset_in), they are written relative and still lead there; the export's
    config_hash is the hash of that file; resuming with the same absolute paths is the same run."""
    import os

    from omegaconf import OmegaConf

    from hybridrl.policy import config_hash, load_policy

    _, d0 = run(tmp_path, "demos", ["algo=bc", "algo.demo_keep=all", "eval.final=false",
                                    "eval.export=false"])
    data = d0 / "data" / "round_0"
    ov = ["algo=bc", f"algo.dataset_in={data}", "eval.final=false"]
    s, d = run(tmp_path, "fit", ov)
    assert os.path.isabs(s["run_dir"]) and os.path.isabs(str(data))  # given absolute
    saved = OmegaConf.to_container(OmegaConf.load(d / "config.yaml"))
    assert [v for v in _strings(saved) if os.path.isabs(v)] == []
    assert (ROOT / saved["run_dir"]).resolve() == d.resolve()
    assert (ROOT / saved["algo"]["dataset_in"]).resolve() == data.resolve()
    h = config_hash(saved)
    assert s["config_hash"] == h == load_policy(s["export"]["onnx"]).metadata["config_hash"]
    assert train.portable_config({"a": ["/x/y", "rel/z", 3]}, "/x") == {"a": ["y", "rel/z", 3]}
    cfg = config(TINY + ov + ["resume=true"])
    cfg["run_dir"] = str(d)
    train.run_pipeline(cfg, d, teacher_api=StandInAPI)  # no "differs from the run's"
