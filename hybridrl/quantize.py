"""Reduced-precision variants of an exported student (ONNX Runtime quantization).

A variant is a new ONNX file beside the float export, with the float file's metadata plus a
``quantization`` entry saying what was done; it counts only with its closed-loop settled success
(``scripts/evaluate.py``), which ``scripts/quantize.py`` measures on the float file's goals.

Variants (``VARIANTS``):

* ``int8_dynamic``: per-channel int8 weights, activations quantized per call from their own
  range (ONNX Runtime ``quantize_dynamic``; MatMulInteger).  No calibration.

Every int8 variant stores its weights in the 7-bit range (ONNX Runtime's ``reduce_range``,
recorded as ``weight_range`` in the metadata).  On an x86 CPU without VNNI (AVX2 only, e.g. AMD
Zen 3) ONNX Runtime multiplies u8 activations by s8 weights with ``vpmaddubsw``, whose 16-bit
pair sums saturate at 255 * 127 * 2 > 32767; full-range weights then give actions 0.46 away from
the float network (a [128, 128] student, tests/test_policy_export.py), where the VNNI and AMX
kernels accumulate in 32 bits and are exact.  With 7-bit weights no pair sum can saturate, so
the same file is right on every x86 CPU (measured on AVX2: max action gap 0.023 against 0.46;
u8 x u8 weights gave 0.021 but run a slower kernel on VNNI CPUs).
* ``int8_static``: per-channel int8 weights and int8 activations with ranges calibrated on
  observations the policy meets (QDQ format, ``quantize_static``, MinMax or Percentile).  Only
  the linear layers are quantized: the input normalization, the (sin, cos) encoding, the goal
  error and the output tanh stay fp32.

* ``fp32_folded``: not a quantization: the same fp32 network as a deployment graph, the input
  normalization folded into the first linear layer and the head cut to the action mean
  (``hybridrl.policy.export_folded``), which saves ONNX Runtime about 1.5 us of per-node cost
  per call on a small student (N = 2, [256, 256]: 7.5 against 9.1 us).

``keep_fp32=("first", "last")`` keeps the first linear layer (the one that sees the
millimetre-scale goal error) and the last (whose error is the action's) in float: the inner,
hidden-to-hidden layers hold nearly all the multiply-adds of a wide student ([1024] x 3: 98 %),
so they carry nearly all of the speed-up.

    from hybridrl.quantize import quantize
    quantize("models/n3_widened_student.onnx", "models/n3_widened_student_int8.onnx",
             "int8_static", calib_obs=obs)          # obs: [M, D] float32 observations

The quantization tools of ONNX Runtime are used as they are; what this module adds is the
choice of layers, the calibration reader over an observation array and the metadata.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

VARIANTS = ("int8_dynamic", "int8_static", "fp32_folded")
WEIGHT_RANGE = "7-bit (reduce_range: no 16-bit saturation without VNNI)"


def quantize_dynamic_portable(onnx_in, onnx_out, per_channel: bool = True,
                              nodes_to_exclude=()) -> None:
    """ONNX Runtime's dynamic int8 quantization with 7-bit weights (module docstring: exact on
    CPUs without VNNI as well as with it).  onnx_in / onnx_out: paths."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(onnx_in), str(onnx_out), per_channel=per_channel, reduce_range=True,
                     weight_type=QuantType.QInt8, op_types_to_quantize=["MatMul", "Gemm"],
                     nodes_to_exclude=list(nodes_to_exclude))
CALIB_METHODS = ("minmax", "percentile")


def _linear_nodes(model) -> list[str]:
    """Names of the MatMul / Gemm nodes of an ONNX graph, in graph (= layer) order."""
    return [n.name for n in model.graph.node if n.op_type in ("MatMul", "Gemm")]


class _ObsReader:
    """ONNX Runtime ``CalibrationDataReader`` over an observation array [M, D], in batches."""

    def __init__(self, input_name: str, obs: np.ndarray, batch: int = 256):
        self.input_name, self.obs, self.batch, self.i = input_name, obs, batch, 0

    def get_next(self):
        if self.i >= len(self.obs):
            return None
        x = self.obs[self.i:self.i + self.batch]
        self.i += self.batch
        return {self.input_name: x}

    def rewind(self):
        self.i = 0


def quantize(onnx_in, onnx_out, variant: str, calib_obs: np.ndarray | None = None,
             calib_method: str = "minmax", keep_fp32=(), percentile: float = 99.99) -> dict:
    """Write the ``variant`` of the float ONNX export ``onnx_in`` to ``onnx_out``.

    calib_obs: [M, D] float32 observations (``int8_static`` only; M >= 64).  keep_fp32: any of
    ``"first"``, ``"last"``: linear layers left in float (int8 variants).  Returns the record
    embedded in the file's metadata (``quantization`` for int8, ``variant`` for fp32_folded).
    """
    import onnx
    from onnxruntime.quantization import (CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)

    from .files import atomic_write
    from .policy import _write_onnx_metadata

    if variant not in VARIANTS:
        raise ValueError(f"variant={variant!r}; allowed: {VARIANTS}")
    if calib_method not in CALIB_METHODS:
        raise ValueError(f"calib_method={calib_method!r}; allowed: {CALIB_METHODS}")
    onnx_in, onnx_out = Path(onnx_in), Path(onnx_out)
    model = onnx.load(str(onnx_in))
    meta_props = {e.key: e.value for e in model.metadata_props}
    if "metadata.json" not in meta_props:
        raise ValueError(f"{onnx_in} carries no hybridrl metadata; quantize an export of "
                         "hybridrl.policy.export")
    meta = json.loads(meta_props["metadata.json"])
    input_name = model.graph.input[0].name
    linear = _linear_nodes(model)
    bad = set(keep_fp32) - {"first", "last"}
    if bad:
        raise ValueError(f"keep_fp32={tuple(keep_fp32)!r}; allowed entries: 'first', 'last'")
    if meta.get("quantization") or meta.get("variant"):
        raise ValueError(f"{onnx_in} is already a variant; give the float export")
    if variant == "fp32_folded":
        if keep_fp32:
            raise ValueError(f"keep_fp32={tuple(keep_fp32)!r} applies to the int8 variants only")
        from .policy import actor_from_onnx, export_folded

        actor, _ = actor_from_onnx(onnx_in)
        onnx_out.parent.mkdir(parents=True, exist_ok=True)
        return export_folded(actor, onnx_out, {k: v for k, v in meta.items() if k != "network"},
                             source=onnx_in.name)
    exclude = sorted(({linear[0]} if "first" in keep_fp32 else set())
                     | ({linear[-1]} if "last" in keep_fp32 else set()))
    record = {"variant": variant, "weights": "int8 per channel", "weight_range": WEIGHT_RANGE,
              "source": onnx_in.name, "runtime": "onnxruntime", "float_layers": exclude}
    level = logging.getLogger().level
    logging.getLogger().setLevel(logging.ERROR)  # ONNX Runtime's pre-processing advice
    try:
        if variant == "int8_dynamic":
            record["activations"] = "int8, range per call (dynamic)"

            def write(p):
                # the dynamic quantizer splits a Gemm into <name>_MatMul + <name>_Add first
                quantize_dynamic_portable(onnx_in, p, nodes_to_exclude=exclude
                                          + [f"{e}_MatMul" for e in exclude])
        else:
            if calib_obs is None or len(calib_obs) < 64:
                raise ValueError("int8_static needs calib_obs: at least 64 observations [M, D]")
            obs = np.ascontiguousarray(calib_obs, dtype=np.float32)
            if obs.ndim != 2 or obs.shape[1] != int(meta["network"]["obs_dim"]):
                raise ValueError(f"calib_obs has shape {obs.shape}; the policy takes [M, "
                                 f"{meta['network']['obs_dim']}]")
            method = {"minmax": CalibrationMethod.MinMax,
                      "percentile": CalibrationMethod.Percentile}[calib_method]
            record.update(activations=f"int8, calibrated ({calib_method}"
                          + (f" {percentile}" if calib_method == "percentile" else "") + ")",
                          calibration_observations=int(len(obs)), format="QDQ")
            extra = {"ActivationSymmetric": False, "WeightSymmetric": True}
            if calib_method == "percentile":
                extra["CalibPercentile"] = float(percentile)

            def write(p):
                quantize_static(str(onnx_in), str(p), _ObsReader(input_name, obs),
                                quant_format=QuantFormat.QDQ, per_channel=True,
                                activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                                op_types_to_quantize=["MatMul", "Gemm"],
                                nodes_to_exclude=exclude, calibrate_method=method,
                                reduce_range=True, extra_options=extra)

        def write_all(p):
            write(p)
            _write_onnx_metadata(p, json.dumps({**meta, "quantization": record}, sort_keys=True,
                                               default=str))

        onnx_out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(onnx_out, write_all)
    finally:
        logging.getLogger().setLevel(level)
    return record


__all__ = ["CALIB_METHODS", "VARIANTS", "WEIGHT_RANGE", "quantize", "quantize_dynamic_portable"]
