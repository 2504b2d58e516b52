"""Student network and export: eager, the torch.export program and ONNX Runtime agree;
metadata travels in both files and the sidecar; checkpoints round-trip; the loaded file runs in
the protocol; a .pt2 archive that would unpickle is refused; exports raise no warnings."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hybridrl.policy import (StudentActor, config_hash, export, load_checkpoint, load_policy,
                             save_checkpoint)

torch.set_num_threads(1)


def _actor(encode="none", widths=(64, 64), D=14, n=2, seed=0, goal_error=False):
    torch.manual_seed(seed)
    a = StudentActor(D, n, list(widths), encode, goal_error=goal_error)
    a.set_normalization(torch.randn(256, D) * torch.linspace(0.1, 3, D) + 0.5)
    return a.eval()


@pytest.mark.parametrize("encode,goal_error", [("none", False), ("sincos", False),
                                               ("sincos", True)])
def test_exports_agree_with_the_module(tmp_path, encode, goal_error):
    a = _actor(encode, goal_error=goal_error)
    meta = {"N": 2, "task": "raw", "config_hash": config_hash({"x": 1})}
    paths = export(a, tmp_path / "student", meta)
    obs = torch.randn(64, 14) * 2
    ref = a(obs)
    pt, ox = load_policy(paths["pt2"]), load_policy(paths["onnx"])
    assert pt.kind == "exported_program" and ox.kind == "onnx"
    torch.testing.assert_close(pt(obs), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(ox(obs), ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(ox(obs.numpy()), ref, atol=1e-5, rtol=0)  # numpy input too
    for p in (pt, ox):
        assert p.metadata["N"] == 2 and p.metadata["network"]["encode"] == encode
        assert p.metadata["config_hash"] == meta["config_hash"]
    side = json.loads((tmp_path / "student.json").read_text())
    assert side == pt.metadata == ox.metadata
    assert load_policy(tmp_path / "student.json").kind == "exported_program"
    # a batch size other than the example's (the batch dimension is dynamic in both files)
    for b in (1, 3, 1000):
        x = torch.randn(b, 14)
        torch.testing.assert_close(pt(x), a(x), atol=1e-6, rtol=0)
    # batch of one gives the batch's row
    torch.testing.assert_close(ox(obs[:1]), ref[:1], atol=1e-5, rtol=0)


def test_deterministic_action_is_tanh_mu_and_gaussian_head():
    a = _actor()
    obs = torch.randn(8, 14)
    mu, log_std = a.dist_params(obs)
    torch.testing.assert_close(a(obs), torch.tanh(mu))
    assert mu.shape == log_std.shape == (8, 4)
    assert (a(obs).abs() < 1).all()


def test_sincos_encoding_is_periodic_in_the_joint_angles():
    a = _actor("sincos")
    obs = torch.randn(4, 14)
    shifted = obs.clone()
    shifted[:, 0] += 2 * np.pi  # theta_1
    shifted[:, 4] -= 2 * np.pi  # theta_2
    torch.testing.assert_close(a(obs), a(shifted), atol=1e-5, rtol=0)
    b = _actor("none")
    assert not torch.allclose(b(obs), b(shifted), atol=1e-3)


def test_normalization_statistics_live_in_the_module(tmp_path):
    a = _actor()
    assert a.obs_std.min() > 0 and a.obs_mean.abs().sum() > 0
    save_checkpoint(a, tmp_path / "c.pt", {"info": {"k": 1}})
    b, ck = load_checkpoint(tmp_path / "c.pt")
    assert ck["info"] == {"k": 1}
    torch.testing.assert_close(b.obs_mean, a.obs_mean)
    obs = torch.randn(5, 14)
    torch.testing.assert_close(b(obs), a(obs))


def test_bad_network_configs_name_the_value():
    with pytest.raises(ValueError, match="widths"):
        StudentActor(14, 2, [])
    with pytest.raises(ValueError, match="widths"):
        StudentActor(14, 2, [256, 0])
    with pytest.raises(ValueError, match="encode"):
        StudentActor(14, 2, [8], encode="fourier")
    with pytest.raises(ValueError, match=r"must end in one of"):
        load_policy(__file__)


def test_loaded_export_runs_in_the_protocol(tmp_path):
    from hybridrl.eval.protocol import PolicyAdapter, evaluate
    from hybridrl.plant.params import presets

    a = _actor(widths=(16,))
    paths = export(a, tmp_path / "s", {"N": 2})
    r_file = evaluate(PolicyAdapter(load_policy(paths["onnx"])), presets(2), episodes=3, seed=5,
                      max_steps=15)
    r_mod = evaluate(PolicyAdapter(lambda o: a(o.float())), presets(2), episodes=3, seed=5,
                     max_steps=15)
    np.testing.assert_allclose(r_file.records["final_dist"], r_mod.records["final_dist"],
                               atol=1e-4)


def test_int8_export_is_close_and_carries_metadata(tmp_path):
    a = _actor(widths=(128, 128))
    paths = export(a, tmp_path / "q", {"N": 2}, int8=True)
    q = load_policy(paths["onnx_int8"])
    assert q.kind == "onnx" and q.metadata["N"] == 2 and "int8" in q.metadata["quantization"]
    obs = torch.randn(128, 14)
    gap = (q(obs) - a(obs)).abs().max().item()
    assert 0 < gap < 0.05  # quantized, so not bit-equal, but close


def test_goal_error_feature_is_the_goal_minus_the_end_effector():
    a = _actor(goal_error=True)
    obs = torch.randn(5, 14)
    e = a.encode_obs(obs)
    assert e.shape == (5, 20)
    torch.testing.assert_close(e[:, :14], obs)
    err = obs[:, 11:14] - obs[:, 8:11]
    torch.testing.assert_close(e[:, 14:17], err)
    torch.testing.assert_close(e[:, 17:20], torch.tanh(err / 0.02))
    with pytest.raises(ValueError, match="obs_dim=9"):
        StudentActor(9, 2, [8], goal_error=True)
    assert StudentActor.from_config(a.config()).goal_error


def test_finetune_log_std_reset_keeps_the_cloned_mean():
    from hybridrl.algos.sac_finetune import set_log_std

    a = _actor()
    obs = torch.randn(16, 14)
    mu0, _ = a.dist_params(obs)
    set_log_std(a, -3.0)
    mu1, log_std = a.dist_params(obs)
    torch.testing.assert_close(mu1, mu0)
    torch.testing.assert_close(log_std, torch.full_like(log_std, -3.0))


def test_export_and_load_raise_no_warnings(tmp_path):
    import warnings

    a = _actor("sincos", goal_error=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        paths = export(a, tmp_path / "w", {"N": 2}, int8=True)
        for k in ("pt2", "onnx", "onnx_int8"):
            load_policy(paths[k])(torch.randn(2, 14))


def _rewrite_zip(src, dst, edit):
    import zipfile

    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, edit(item.filename, zin.read(item.filename)))


def test_a_pt2_archive_that_would_unpickle_is_refused(tmp_path):
    from hybridrl.policy import UnsafePolicyFile

    paths = export(_actor(), tmp_path / "s", {"N": 2})
    load_policy(paths["pt2"])  # the file as written loads

    def pickled_weights(name, data):
        if name.endswith("_weights_config.json"):
            cfg = json.loads(data)
            for entry in cfg["config"].values():
                entry["use_pickle"] = True
            return json.dumps(cfg).encode()
        return data

    def pickled_inputs(name, data):
        if "sample_inputs" in name:
            import pickle

            return pickle.dumps(object(), protocol=2)  # not a plain-tensor payload
        return data

    for i, edit in enumerate((pickled_weights, pickled_inputs)):
        bad = tmp_path / f"bad{i}" / "s.pt2"
        bad.parent.mkdir()
        _rewrite_zip(paths["pt2"], bad, edit)
        with pytest.raises(UnsafePolicyFile, match="s.pt2"):
            load_policy(bad)
    not_zip = tmp_path / "junk.pt2"
    not_zip.write_bytes(b"not an archive")
    with pytest.raises(UnsafePolicyFile, match="not a torch.export archive"):
        load_policy(not_zip)


def test_an_onnx_export_rebuilds_its_actor(tmp_path):
    from hybridrl.policy import actor_from_onnx

    a = _actor("sincos", goal_error=True)
    paths = export(a, tmp_path / "s", {"N": 2, "task": "raw"})
    b, meta = actor_from_onnx(paths["onnx"])
    assert meta["task"] == "raw" and b.config() == a.config()
    obs = torch.randn(16, 14)
    torch.testing.assert_close(b(obs), a(obs), atol=0, rtol=0)


def test_batch_of_one_runs_through_the_bound_buffers_and_matches_run(tmp_path):
    a = _actor(widths=(32, 32))
    lp = load_policy(export(a, tmp_path / "s", {"N": 2})["onnx"], threads=1)
    assert lp._binding is not None
    xs = torch.randn(5, 14) * 2
    for x in xs:  # successive calls on different observations: no stale buffer
        x1 = x[None]
        ref = lp.session.run(None, {lp.input_name: x1.numpy()})[0]
        y = lp.run_one(x1.numpy())
        np.testing.assert_array_equal(y, ref)
        torch.testing.assert_close(lp(x1), a(x1), atol=1e-5, rtol=0)
        np.testing.assert_array_equal(lp.run_one(x1.numpy().astype(np.float64)), ref)
    y0 = lp.run_one(xs[:1].numpy())
    lp.run_one(xs[1:2].numpy())
    np.testing.assert_array_equal(y0, lp.session.run(None, {lp.input_name: xs[:1].numpy()})[0])
    # other batch sizes go through run
    torch.testing.assert_close(lp(xs), a(xs), atol=1e-5, rtol=0)


@pytest.mark.parametrize("encode,goal_error", [("none", False), ("sincos", True)])
def test_folded_export_acts_as_the_module_with_three_linear_nodes(tmp_path, encode, goal_error):
    import onnx

    from hybridrl.policy import actor_from_onnx, export_folded

    a = _actor(encode, goal_error=goal_error)
    rec = export_folded(a, tmp_path / "s_folded.onnx", {"N": 2, "task": "raw"})
    lp = load_policy(tmp_path / "s_folded.onnx", threads=1)
    ops = [n.op_type for n in onnx.load(str(tmp_path / "s_folded.onnx")).graph.node]
    if goal_error:  # the encoding stays in front; its Div is the goal error's saturation
        assert ops.count("Gemm") == 3 and "Split" not in ops and ops[-6:] == [
            "Gemm", "Relu", "Gemm", "Relu", "Gemm", "Tanh"]
    else:
        assert ops == ["Gemm", "Relu", "Gemm", "Relu", "Gemm", "Tanh"]
    assert lp.metadata["variant"] == rec and rec["variant"] == "fp32_folded"
    assert lp.metadata["network"] == a.config() and lp.metadata["task"] == "raw"
    obs = torch.randn(256, 14) * 2
    torch.testing.assert_close(lp(obs), a(obs), atol=1e-5, rtol=0)
    torch.testing.assert_close(lp(obs[:1]), a(obs[:1]), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="initializers do not match"):
        actor_from_onnx(tmp_path / "s_folded.onnx")


def test_bench_files_times_every_file_of_an_export_and_the_floors(tmp_path):
    from pathlib import Path

    from scriptload import load_script

    from hybridrl.policy import export_folded

    bp = load_script("scripts/bench_policy.py", "bench_policy")
    a = _actor(widths=(16, 16))
    paths = export(a, tmp_path / "s", {"N": 2})
    export_folded(a, tmp_path / "s_folded.onnx", {"N": 2})
    r = bp.bench_files(Path(paths["onnx"]), repeats=20, warmup=2, rounds=2)
    assert set(r["files"]) == {"s.pt2", "s.onnx", "s_folded.onnx"}
    assert r["files"]["s_folded.onnx"]["variant"] == "fp32_folded"
    for v in r["files"].values():
        assert v["median_us"] > 0 and len(v["round_medians_us"]) == 2
    assert {"torch_call", "session_run"} <= set(r["files"]["s.onnx"])
    assert any(k.startswith("floor: identity") for k in r["floors"])
    assert r["numpy_diff"] < 1e-5  # the numpy reference computes the same actions
    assert r["best_file"] in r["files"] and r["target_us"] == 10.0


def test_an_aotinductor_package_is_refused_as_compiled_code(tmp_path):
    """The layout of ``torch._inductor.aoti_compile_and_package``'s output (checked on torch
    2.13): the model is a native library under ``data/aotinductor/model/``, which loading
    would ``dlopen``; the archive is refused before anything in it is read as a model."""
    import zipfile

    from hybridrl.policy import UnsafePolicyFile

    paths = export(_actor(), tmp_path / "s", {"N": 2})
    bad = tmp_path / "aoti" / "s.pt2"
    bad.parent.mkdir()
    with zipfile.ZipFile(paths["pt2"]) as zin, zipfile.ZipFile(bad, "w") as zout:
        for item in zin.infolist():
            zout.writestr(item, zin.read(item.filename))
        zout.writestr("s/data/aotinductor/model/abc.wrapper.so", b"\x7fELF")
        zout.writestr("s/data/aotinductor/model/abc.wrapper.cpp", b"// generated")
    with pytest.raises(UnsafePolicyFile, match="compiled code"):
        load_policy(bad)


def test_the_sidecar_says_what_made_the_file(tmp_path):
    """Every export records its provenance: the git commit it was made at (this checkout's),
    the library versions and the CPU; a folded variant records its own, not its source's."""
    import re
    import subprocess
    from pathlib import Path

    from hybridrl.policy import export_folded

    paths = export(_actor(), tmp_path / "s", {"N": 2, "provenance": {"stale": True}})
    meta = json.loads(Path(paths["json"]).read_text())
    prov = meta["provenance"]
    assert "stale" not in prov  # the file's own, made now
    head = subprocess.run(["git", "-C", str(Path(__file__).resolve().parents[1]), "rev-parse",
                           "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:
        assert prov["git_commit"] == head.stdout.strip()
        assert isinstance(prov["git_dirty"], bool)
    else:  # not a git checkout (an sdist): unknown, not made up
        assert prov["git_commit"] is None
    assert prov["versions"]["torch"] == torch.__version__
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", prov["created_utc"])
    assert load_policy(paths["onnx"]).metadata["provenance"] == prov  # embedded as well
    export_folded(_actor(), tmp_path / "f.onnx", meta)
    assert load_policy(tmp_path / "f.onnx").metadata["provenance"]["created_utc"] >= \
        prov["created_utc"]
