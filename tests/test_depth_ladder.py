"""The depth ladder refits one DAgger aggregate at several depths and scores each refit."""

import json
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)


def _load(name, path):
    return load_script(str(path.relative_to(ROOT)), name)


def test_ladder_refits_the_aggregate_at_each_depth(tmp_path):
    train = _load("train_script", ROOT / "scripts" / "train.py")
    ladder = _load("depth_ladder", ROOT / "scripts" / "experiments" / "depth_ladder.py")
    over = ["algo=dagger", "teacher=lqr", "labeller.backend=serial", "progress=false",
            "eval.teacher=false", "eval.final=false", "eval.export=false", "env.max_steps=30",
            "budget.demo_episodes=4", "budget.rollout_batch=4", "budget.dagger_episodes=3",
            "budget.dagger_rounds=1", "budget.epochs=1", "budget.round_eval_episodes=2",
            "fit.batch_size=128", "student.widths=[16,16]", "algo.stop_on_plateau=false",
            "algo.demo_keep=all"]
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = OmegaConf.to_container(compose("config", overrides=over), resolve=True)
    run = tmp_path / "run"
    cfg["run_dir"] = str(run)
    s = train.run_pipeline(cfg, run)
    out_json = tmp_path / "ladder.json"
    out = ladder.main([f"run_dir={run}", "depths=[1,3]", "width=8", "epochs=1", "episodes=2",
                       "seeds=[1000]", f"out={out_json}"])
    assert out["aggregate"] == s["aggregate"]
    d1, d3 = out["depths"]["1"], out["depths"]["3"]
    # two more hidden [8] layers: 2 x (8 * 8 + 8) parameters more, nothing else changes
    assert d3["parameters"] == d1["parameters"] + 2 * (8 * 8 + 8)
    for d in (d1, d3):
        r = d["pooled"]["success"]
        assert r["n"] == 2 and 0 <= r["k"] <= 2
        assert d["fit"]["epochs"] == 1
    assert json.loads(out_json.read_text())["table_md"].count("\n") == 3
    # a run that selects checkpoints by closed-loop success keeps that rule in the ladder
    saved = run / "config.yaml"
    c = OmegaConf.to_container(OmegaConf.load(saved))
    c["fit"].update(select="success", select_every=1, select_episodes=2)
    OmegaConf.save(OmegaConf.create(c), saved)
    calls, real = [], ladder.selection_fn

    def recording(ctx, cfg, seed):  # the ladder's selection, its rates as returned
        fn = real(ctx, cfg, seed)

        def score(actor):
            rate = fn(actor)
            calls.append((seed, cfg["fit"]["select_episodes"], rate))
            return rate
        return score

    ladder.selection_fn = recording
    try:
        out = ladder.main([f"run_dir={run}", "depths=[2]", "width=8", "epochs=1", "episodes=2",
                           "seeds=[1000]", f"work_dir={tmp_path / 'w2'}"])
    finally:
        ladder.selection_fn = real
    # one epoch, selected on DAgger's held-out seed with the run's episodes: the one rate taken
    # is the kept checkpoint's, and it is a rate of 2 episodes
    fit = out["depths"]["2"]["fit"]
    assert [(sd, ep) for sd, ep, _ in calls] == [(90_000 + cfg["seed"], 2)]
    assert fit["select_success"] == calls[0][2] and fit["best_epoch"] == 1
    assert fit["select_success"] * 2 in (0.0, 1.0, 2.0)
