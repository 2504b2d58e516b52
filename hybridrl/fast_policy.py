"""One arm's decisions of an exported (plain, stateless) student in one compiled call.

At batch 1 the student's forward pass is a few tens of thousands of multiply-adds, and ONNX
Runtime's per-call work (binding, the graph's node dispatch) is a large share of it on a CPU
without AVX-512 (issue 22: the folded [512, 128] N = 2 graph takes about 30 us per call on the
2 GHz Zen 1, where its arithmetic is ~5 us).  ``FastPolicy`` runs the same network in numba
float32 with the export's own weights (``robust._fast_mlp_flat``, the kernel of
``FastRobustPolicy``: the input normalization folded into the first layer, narrow layers as rows
of W^T, wide ones as dot products four rows at a time or, for mostly-zero ReLU inputs, as rows
of W^T with the zero rows skipped).  Its actions equal the ONNX graph's to float32 round-off
(``tests/test_fast_policy.py``); score it in closed loop like any approximate file
(``scripts/evaluate.py policy=... fast=true``).
"""

from __future__ import annotations

import numpy as np
import torch

from .robust import (_I_HEAD, _I_LAYERS, _I_NL, _I_NREST, _I_NTH, _I_RELU, _I_REST, _I_SINCOS,
                     _I_TH, _I_WIDTH, _fast_mlp_flat, _mlp_arrays, _pack_layers, numba,
                     numba_fastmath)

_F64 = np.dtype(np.float64)


@numba_fastmath
def _fast_act(obs, ipar, wf, a_out):
    """obs [D] float64 -> a_out [2N] float32, the deterministic action tanh(mu).  wf: the
    weights, then the work vector (D + 2 * width + 2N floats) at ipar[_I_HEAD + ...] (packed by
    ``FastPolicy``).  Returns 1 (and leaves a_out) when obs or a_out has the wrong width."""
    d, w0 = ipar[_I_HEAD], ipar[_I_HEAD + 1]
    width, na = ipar[_I_WIDTH], a_out.shape[0]
    if obs.shape[0] != d or na != ipar[_I_HEAD + 2]:
        return 1
    o_s = wf[w0:w0 + d]
    for i in range(d):
        o_s[i] = obs[i]
    h0 = wf[w0 + d:w0 + d + width]
    h1 = wf[w0 + d + width:w0 + d + 2 * width]
    out = np.empty(na)
    _fast_mlp_flat(o_s, ipar, wf, h0, h1, out)
    for j in range(na):
        a_out[j] = out[j]
    return 0


class FastPolicy:
    """``FastPolicy(path)``: an exported student (``.onnx`` of ``policy.export``) as one compiled
    call per decision.  ``step(obs [D]) -> action [2N]`` (numpy float32) for one arm;
    ``__call__(obs [B, D])`` row by row, so ``eval.protocol`` can score it (``PolicyAdapter``).
    Encode ``none`` / ``sincos`` students with ReLU or tanh and no goal-error input (others are
    refused with the reason)."""

    stateful = False

    def __init__(self, path):
        from .policy import actor_from_onnx

        if numba is None:
            raise RuntimeError("FastPolicy needs numba (pip install numba)")
        actor, meta = actor_from_onnx(path)
        self.metadata, self.action_mode = meta, meta.get("action_mode", "normalized")
        self.path = str(path)
        self.n = int(meta["N"])
        self.obs_dim = int(meta["obs_dim"])
        sincos, th_idx, rest_idx, Ws, bs, relu = _mlp_arrays(actor)
        layers, wf, width = _pack_layers(Ws, bs)
        tail = [th_idx, rest_idx, np.array(layers, np.int64)]
        ip = np.zeros(_I_HEAD + 3, np.int64)
        ip[[_I_SINCOS, _I_RELU, _I_NL, _I_WIDTH]] = int(sincos), int(relu), len(Ws), width
        o = ip.size
        for k, arr in zip((_I_TH, _I_REST, _I_LAYERS), tail):
            ip[k] = o
            o += arr.size
        ip[_I_NTH], ip[_I_NREST] = th_idx.size, rest_idx.size
        # the observation width, the work vector's offset in wf, the action width
        ip[_I_HEAD:] = self.obs_dim, wf.size, 2 * self.n
        self._ipar = np.concatenate([ip] + [np.asarray(a, np.int64) for a in tail])
        self._wf = np.concatenate([wf, np.zeros(self.obs_dim + 2 * width, np.float32)])
        self.step(np.zeros(self.obs_dim))  # compile (or load numba's cache)

    def step(self, obs) -> np.ndarray:
        """obs [D] (numpy float) -> action [2N] float32."""
        a = np.empty(2 * self.n, np.float32)
        if type(obs) is np.ndarray and obs.dtype is _F64 and obs.ndim == 1:
            if _fast_act(obs, self._ipar, self._wf, a) == 0:
                return a
        obs = np.ascontiguousarray(obs, dtype=np.float64).reshape(-1)
        if obs.shape[0] != self.obs_dim:
            raise ValueError(f"FastPolicy.step: an observation of {obs.shape[0]} entries; "
                             f"allowed: {self.obs_dim}")
        _fast_act(obs, self._ipar, self._wf, a)
        return a

    def __call__(self, obs, carry=None):
        o = np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs, np.float64)
        if o.ndim == 1:
            o = o[None]
        return torch.from_numpy(np.stack([self.step(o[b]) for b in range(o.shape[0])]))


__all__ = ["FastPolicy"]
