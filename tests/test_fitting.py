"""The supervised fit (hybridrl.algos.fitting): bf16 and fp32 fits of one dataset reach
comparable validation loss, a warm start computes the previous student's function exactly, the
precision switch and the thread context."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest
import torch

from hybridrl.algos import fitting as F
from hybridrl.algos.common import _NullBar
from hybridrl.config import train_config
from hybridrl.data import schema as S
from hybridrl.pipeline import config
from hybridrl.plant.params import presets

torch.set_num_threads(1)


def _dataset(n=2, episodes=60, T=40, seed=0):
    """Schema rows whose teacher action is a smooth nonlinear function of the observation."""
    g = torch.Generator().manual_seed(seed)
    D, A = 4 * n + 6, 2 * n
    M = episodes * T
    obs = torch.randn(M, D, generator=g)
    W = torch.randn(D, A, generator=g) / D ** 0.5
    target = torch.tanh(obs @ W + 0.3 * torch.sin(2 * obs[:, :A]))
    ach = torch.randn(M, 3, generator=g) * 0.05
    des = ach + torch.randn(M, 3, generator=g) * 0.01
    td = S.empty(D, n, M)
    td.set(S.OBS, obs)
    td.set(S.TEACHER_ACTION, target)
    td.set(S.ACHIEVED, ach)
    td.set(S.DESIRED, des)
    td.set(S.EPISODE, torch.arange(episodes).repeat_interleave(T).view(M, 1))
    td.set(S.STEP, torch.arange(T).repeat(episodes).view(M, 1))
    td.set(S.ROUND, torch.zeros(M, 1, dtype=torch.int64))
    td.set(S.WEIGHT, torch.ones(M, 1))
    return td


def _cfg(precision, epochs=30, widths=(64, 64)):
    """The typed config of these overrides (every other key as conf/ gives it)."""
    return train_config(config([
        f"student.widths=[{','.join(map(str, widths))}]", "student.encode=none",
        f"fit.epochs={epochs}", "fit.batch_size=256", "fit.lr=3e-3", "fit.lr_schedule=cosine",
        "fit.lr_min=1e-5", "fit.target_clip=0.999", "fit.w_h=6.0", "fit.val_frac=0.2",
        "fit.select=last", "fit.device=cpu", f"fit.precision={precision}", "fit.threads=1"]))


def _ctx(tmp_path, n=2):
    return SimpleNamespace(run_dir=tmp_path, params=presets(n), resume=False, progress=_NullBar,
                           log=lambda *a: None)


@pytest.mark.skipif(not F.cpu_has_bf16(), reason="this CPU has no native bf16")
def test_bf16_and_fp32_fits_reach_comparable_validation_loss(tmp_path):
    data = _dataset()
    out = {}
    for prec in ("fp32", "bf16"):
        _, info = F.fit_student(_ctx(tmp_path / prec), _cfg(prec), data, "fit", seed=0)
        assert info["precision"] == prec
        out[prec] = info["val_mse"]
    # both learn the function (a constant predictor's MSE is the target variance, ~0.3)
    var = float(data.get(S.TEACHER_ACTION).var(0).mean())
    assert out["fp32"] < 0.1 * var and out["bf16"] < 0.1 * var, (out, var)
    # and bf16's rounding costs little against fp32's loss
    assert abs(out["bf16"] - out["fp32"]) < 0.25 * out["fp32"] + 2e-4, out


def test_warm_start_preserves_the_function_and_renormalizes(tmp_path):
    data = _dataset(seed=1)
    prev, _ = F.fit_student(_ctx(tmp_path / "a"), _cfg("fp32", epochs=2), data, "a", seed=0)
    cfg = _cfg("fp32")
    new = F.new_student(cfg, prev.obs_dim, prev.n)
    shifted = data.get(S.OBS) * 3.0 + 1.5  # other statistics than prev was normalized on
    F.warm_start_from(new, prev, shifted)
    assert torch.allclose(new.obs_mean, shifted.mean(0), atol=1e-5)
    assert not torch.allclose(new.obs_mean, prev.obs_mean, atol=1e-2)
    x = torch.randn(500, prev.obs_dim)
    with torch.no_grad():
        assert torch.allclose(new(x), prev(x), atol=1e-5)
    # a warm-started fit starts where prev ended: its first epoch's val MSE is no worse
    cold, ic = F.fit_student(_ctx(tmp_path / "c"), _cfg("fp32", epochs=1), data, "c", seed=3)
    warm, iw = F.fit_student(_ctx(tmp_path / "w"), _cfg("fp32", epochs=1), data, "w", seed=3,
                             init=prev)
    assert iw["warm_start"] and not ic["warm_start"]
    assert iw["val_mse"] < ic["val_mse"]


def test_warm_start_refuses_another_architecture():
    a = F.new_student(_cfg("fp32", widths=(32,)), 14, 2)
    b = F.new_student(_cfg("fp32", widths=(64,)), 14, 2)
    with pytest.raises(ValueError, match="same architecture"):
        F.warm_start_from(a, b, torch.randn(10, 14))


def test_precision_switch_and_threads():
    cpu = torch.device("cpu")
    assert F.resolve_precision("fp32", cpu) == "fp32"
    assert F.resolve_precision("bf16", cpu) == "bf16"
    assert F.resolve_precision("auto", cpu) == ("bf16" if F.cpu_has_bf16() else "fp32")
    with pytest.raises(ValueError, match="fit.precision='fp16'"):
        F.resolve_precision("fp16", cpu)
    before = torch.get_num_threads()
    with F.fit_threads(2) as n:
        assert n == 2 and torch.get_num_threads() == 2
    assert torch.get_num_threads() == before
    with pytest.raises(ValueError, match="fit.threads"):
        with F.fit_threads(-1):
            pass


def test_tube_needs_jacobian_labels(tmp_path):
    cfg = _cfg("fp32", epochs=1)  # past pipeline.validate (which refuses it): the fit's check
    cfg = dataclasses.replace(cfg, fit=dataclasses.replace(cfg.fit, tube_radius=0.5))
    with pytest.raises(ValueError, match="label_jac"):
        F.fit_student(_ctx(tmp_path), cfg, _dataset(), "t", seed=0)
