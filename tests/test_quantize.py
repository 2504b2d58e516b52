"""Quantized variants of an export: each variant is written with the float file's metadata and
a record of what was quantized, keeps the chosen layers in float, acts close to the float file
on observations from its training distribution, and bad requests are refused by name."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from hybridrl.policy import StudentActor, export, load_policy
from hybridrl.quantize import quantize

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def float_export(tmp_path_factory):
    torch.manual_seed(0)
    a = StudentActor(14, 2, [128, 128, 128])
    a.set_normalization(torch.randn(512, 14) * torch.linspace(0.1, 3, 14) + 0.5)
    a.eval()
    d = tmp_path_factory.mktemp("q")
    paths = export(a, d / "s", {"N": 2, "task": "raw"})
    obs = (torch.randn(1024, 14) * a.obs_std + a.obs_mean).numpy().astype(np.float32)
    return a, paths["onnx"], obs, d


def _ops(path):
    return [n.op_type for n in onnx.load(str(path)).graph.node]


@pytest.mark.parametrize("variant,keep", [("int8_dynamic", ()), ("int8_dynamic", ("first", "last")),
                                          ("int8_static", ()), ("int8_static", ("first", "last"))])
def test_variants_act_close_to_the_float_file_and_say_what_they_are(float_export, variant, keep):
    a, src, obs, d = float_export
    out = d / f"{variant}_{len(keep)}.onnx"
    rec = quantize(src, out, variant, calib_obs=obs[:512] if variant == "int8_static" else None,
                   keep_fp32=keep)
    q, f = load_policy(out), load_policy(src)
    assert q.metadata["quantization"] == rec and rec["variant"] == variant
    assert q.metadata["task"] == "raw" and q.metadata["network"] == f.metadata["network"]
    x = torch.from_numpy(obs[512:])
    gap = (q(x) - f(x)).abs()
    assert 0 < gap.max().item() < 0.1 and gap.mean().item() < 0.01
    ops = _ops(out)
    quant_ops = {"int8_dynamic": "MatMulInteger", "int8_static": "QuantizeLinear"}[variant]
    assert quant_ops in ops
    names = [n.name for n in onnx.load(str(out)).graph.node]
    weights_int8 = {m.split(".weight_DequantizeLinear")[0] for m in names
                    if m.endswith(".weight_DequantizeLinear")}
    layers = ["actor.trunk.0", "actor.trunk.2", "actor.trunk.4", "actor.head"]
    inner = set(layers[1:3]) if keep else set(layers)  # int8 layers; the rest stay float
    assert len(rec["float_layers"]) == 4 - len(inner)
    if variant == "int8_dynamic":
        assert ops.count("MatMulInteger") == len(inner) and ops.count("MatMul") == 4 - len(inner)
    else:
        assert weights_int8 == inner


def test_bad_requests_are_refused_by_name(float_export):
    a, src, obs, d = float_export
    with pytest.raises(ValueError, match="variant='fp8'"):
        quantize(src, d / "x.onnx", "fp8")
    with pytest.raises(ValueError, match="calib_obs"):
        quantize(src, d / "x.onnx", "int8_static")
    with pytest.raises(ValueError, match=r"shape \(100, 9\)"):
        quantize(src, d / "x.onnx", "int8_static", calib_obs=np.zeros((100, 9), np.float32))
    with pytest.raises(ValueError, match="keep_fp32"):
        quantize(src, d / "x.onnx", "int8_dynamic", keep_fp32=("middle",))


def test_the_folded_variant_is_the_float_network_in_three_gemm_nodes(float_export):
    a, src, obs, d = float_export
    out = d / "folded.onnx"
    rec = quantize(src, out, "fp32_folded")
    q, f = load_policy(out), load_policy(src)
    assert q.metadata["variant"] == rec and rec["variant"] == "fp32_folded"
    assert "quantization" not in q.metadata and q.metadata["network"] == f.metadata["network"]
    assert _ops(out) == ["Gemm", "Relu"] * 3 + ["Gemm", "Tanh"]
    x = torch.from_numpy(obs[512:])
    torch.testing.assert_close(q(x), f(x), atol=2e-6, rtol=0)
    with pytest.raises(ValueError, match="int8 variants only"):
        quantize(src, d / "x.onnx", "fp32_folded", keep_fp32=("first",))
    with pytest.raises(ValueError, match="already a variant"):
        quantize(out, d / "x.onnx", "int8_dynamic")
