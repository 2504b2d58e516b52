"""The student network, its export (torch.export and ONNX) and loading.

The student is the stock SAC-style actor (paper, "Distillation with DAgger"): an MLP trunk of
configurable widths (``[256, 256]`` at N = 2, ``[1024] * 3`` at N = 3) with a Gaussian head
(mu, log sigma) [2N] each; the deterministic action is tanh(mu).  Two input stages live inside
the module, so that an exported file takes the env's *raw* observation:

* optional (sin theta, cos theta) encoding of the joint angles of the x_slow block
  (``encode="sincos"``), for an env whose observation carries raw angles (4N + 6 wide);
* observation normalization (o - mean) / std with statistics stored as buffers
  (``set_normalization``), computed on the training data after encoding.

    actor = StudentActor(obs_dim=14, n=2, widths=[256, 256])
    a = actor(obs)                  # [B, 2N] in (-1, 1), tanh(mu)
    mu, log_std = actor.dist_params(obs)

``export(actor, "out/student", metadata)`` writes ``student.pt2`` (a ``torch.export``
ExportedProgram, metadata in the archive's ``extra/metadata.json``), ``student.onnx`` (metadata
in ``metadata_props``) and ``student.json``; ``load_policy(path)`` returns a callable
obs [B, D] -> action [B, 2N] for either file (ONNX Runtime for .onnx), which
``hybridrl.eval.protocol.PolicyAdapter`` wraps (an ONNX file's batch of one through
preallocated, bound buffers: ``LoadedPolicy.run_one``).
``export_folded(actor, "out/student_folded.onnx")`` writes the same network as a deployment
graph (normalization folded into the first layer, the head cut to mu).  Loading never unpickles: checkpoints load with
``weights_only=True`` and a .pt2 archive is checked against an allowlist of the members and
formats this module writes before ``torch.export.load`` (``check_pt2_archive``, in
``hybridrl.pt2_archive``): a pickled payload, compiled code (an AOTInductor package), an
unknown member or a string of the program that loading would evaluate is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .files import atomic_write, torch_save_atomic
from .pt2_archive import UnsafePolicyFile, check_pt2_archive  # re-exported: policy's API
from .layouts import ObsLayout, SlowLayout
from .sysinfo import provenance

ENCODINGS = ("none", "sincos")
LOG_STD_MIN, LOG_STD_MAX = -10.0, 2.0
GOAL_ERROR_SCALE = 0.02  # m, saturation scale of the goal-error feature (2x the 10 mm tolerance)
GOAL_ERROR_DIM = 6  # the goal-error features: e = p_goal - p_ee [3] and tanh(e / scale) [3]


def config_hash(cfg) -> str:
    """Stable short hash of a (JSON-able) config: 12 hex digits of sha256."""
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:12]


class StudentActor(nn.Module):
    """SAC-style Gaussian actor over the raw observation.  See the module docstring.

    obs_dim: D of the env's observation.  n: segments N (action [2N]).  widths: hidden widths.
    encode: ``"none"`` or ``"sincos"`` (encode the N joint angles at obs[..., 0:4N:4], the
    x_slow layout [theta, theta_dot, L, L_dot] per segment).  activation: ``"relu"`` | ``"tanh"``
    | ``"elu"``.  goal_error: append the goal error e = p_goal - p_ee [3] (obs[..., 4N+3:4N+6]
    minus obs[..., 4N:4N+3]) and its saturated form tanh(e / GOAL_ERROR_SCALE) [3] to the
    network's input.  Both are linear/elementwise functions of the observation, but the
    normalized observation carries a 10 mm error as a difference of two inputs of ~0.1 m spread;
    the explicit, saturated error gives the first layer millimetre resolution near the goal,
    where the settled criterion is decided (measured at N = 2: see docs/results.md).
    """

    def __init__(self, obs_dim: int, n: int, widths=(256, 256), encode: str = "none",
                 activation: str = "relu", goal_error: bool = False):
        super().__init__()
        widths = [int(w) for w in widths]
        if not widths or any(w < 1 for w in widths):
            raise ValueError(f"widths={widths!r} must be a non-empty list of positive integers")
        if encode not in ENCODINGS:
            raise ValueError(f"encode={encode!r}; allowed: {ENCODINGS}")
        acts = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}
        if activation not in acts:
            raise ValueError(f"activation={activation!r}; allowed: {sorted(acts)}")
        if encode == "sincos" and obs_dim < 4 * n:
            raise ValueError(f"obs_dim={obs_dim} is too small for a 4N = {4 * n} x_slow block")
        if goal_error and obs_dim < 4 * n + 6:
            raise ValueError(f"goal_error needs the [x_slow (4N), p_ee, p_goal] layout: obs_dim="
                             f"{obs_dim} < 4N + 6 = {4 * n + 6}")
        self.obs_dim, self.n, self.act_dim = int(obs_dim), int(n), 2 * int(n)
        self.widths, self.encode, self.activation = widths, encode, activation
        self.goal_error = bool(goal_error)
        self.layout = ObsLayout(n)  # the default layout's x_slow, p_ee, p_goal blocks
        self.enc_dim = (obs_dim + (n if encode == "sincos" else 0)
                        + (GOAL_ERROR_DIM if goal_error else 0))
        layers, d = [], self.enc_dim
        for w in widths:
            layers += [nn.Linear(d, w), acts[activation]()]
            d = w
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(d, 2 * self.act_dim)
        self.register_buffer("obs_mean", torch.zeros(self.enc_dim))
        self.register_buffer("obs_std", torch.ones(self.enc_dim))
        th = torch.tensor([self.layout.x_slow.start + k for k in SlowLayout(n).theta])
        self.register_buffer("theta_idx", th)
        rest = torch.tensor([i for i in range(obs_dim) if not (encode == "sincos" and i in
                                                               set(th.tolist()))])
        self.register_buffer("rest_idx", rest)

    # ------------------------------------------------------------------------------------------
    def encode_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., D] -> encoded [..., D'] (sin, cos of the angles first when encoding; the
        goal error and its saturated form last with ``goal_error``)."""
        out = obs
        if self.encode == "sincos":
            th = obs.index_select(-1, self.theta_idx)
            out = torch.cat([th.sin(), th.cos(), obs.index_select(-1, self.rest_idx)], -1)
        if self.goal_error:
            e = obs[..., self.layout.p_goal] - obs[..., self.layout.p_ee]
            out = torch.cat([out, e, torch.tanh(e / GOAL_ERROR_SCALE)], -1)
        return out

    def set_normalization(self, obs: torch.Tensor, min_std: float = 1e-3) -> None:
        """Store mean/std of ``obs`` [M, D] (after encoding) as the input normalization."""
        e = self.encode_obs(obs.to(self.obs_mean.dtype))
        self.obs_mean.copy_(e.mean(0))
        self.obs_std.copy_(e.std(0).clamp_min(min_std))

    def dist_params(self, obs: torch.Tensor, fp32_head: bool = False):
        """obs [..., D] -> (mu [..., 2N], log_std [..., 2N]) of the pre-tanh Gaussian.

        fp32_head: the output layer runs in float32 outside any autocast region (the trunk may
        run in bf16), so that mu and log_std, and SAC's log-probabilities of tanh-squashed
        actions computed from them, keep float32 precision (bf16 rounds tanh(x) to 1 for
        |x| > 3 and the log-probability's log(1 - tanh^2) then blows up).
        """
        h = self.trunk((self.encode_obs(obs) - self.obs_mean) / self.obs_std)
        if fp32_head:
            with torch.autocast(h.device.type, enabled=False):
                mu, log_std = self.head(h.float()).chunk(2, -1)
        else:
            mu, log_std = self.head(h).chunk(2, -1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., D] -> deterministic action tanh(mu) [..., 2N]."""
        mu, _ = self.dist_params(obs)
        return torch.tanh(mu)

    def config(self) -> dict:
        return {"obs_dim": self.obs_dim, "n": self.n, "widths": self.widths,
                "encode": self.encode, "activation": self.activation,
                "goal_error": self.goal_error}

    @classmethod
    def from_config(cls, cfg: dict) -> "StudentActor":
        return cls(cfg["obs_dim"], cfg["n"], cfg["widths"], cfg.get("encode", "none"),
                   cfg.get("activation", "relu"), bool(cfg.get("goal_error", False)))


class _Deterministic(nn.Module):
    """tanh(mu) only (what gets exported)."""

    def __init__(self, actor: StudentActor):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)


def save_checkpoint(actor: StudentActor, path, extra: dict | None = None) -> Path:
    """Atomically write ``{"config", "state_dict", **extra}`` to ``path`` (torch.save)."""
    return torch_save_atomic({"config": actor.config(), "state_dict": actor.state_dict(),
                              **(extra or {})}, path)


def load_checkpoint(path) -> tuple[StudentActor, dict]:
    """-> (actor, the whole checkpoint dict)."""
    ck = torch.load(path, map_location="cpu", weights_only=True)
    actor = StudentActor.from_config(ck["config"])
    actor.load_state_dict(ck["state_dict"])
    return actor.eval(), ck


_MAX_BATCH = 1 << 20


def _quiet_export():
    """A context for torch's exporters: their advice to the user of torch (a FutureWarning of
    torch's own pytree code, the ONNX registry's notes on torchvision) is not this user's."""
    import contextlib
    import logging
    import warnings

    @contextlib.contextmanager
    def ctx():
        loggers = [logging.getLogger(n) for n in ("torch.onnx", "torch.export", "torch._export",
                                                  "onnxscript")]
        levels = [lg.level for lg in loggers]
        for lg in loggers:
            lg.setLevel(logging.ERROR)
        try:
            with warnings.catch_warnings():
                # torch's own pytree deprecation, raised inside torch.export (via copyreg)
                warnings.filterwarnings("ignore", message=r"`isinstance\(treespec",
                                        category=FutureWarning)
                warnings.filterwarnings("ignore", category=UserWarning, module=r"torch\.onnx")
                yield
        finally:
            for lg, lv in zip(loggers, levels):
                lg.setLevel(lv)

    return ctx()


def exported_program(actor: StudentActor) -> "torch.export.ExportedProgram":
    """``torch.export`` of the deterministic policy obs [B, D] -> action [B, 2N], B dynamic."""
    det = _Deterministic(actor).eval()
    batch = torch.export.Dim("B", min=1, max=_MAX_BATCH)
    with torch.no_grad(), _quiet_export():
        return torch.export.export(det, (torch.zeros(2, actor.obs_dim),),
                                   dynamic_shapes=({0: batch},))


def _write_onnx_metadata(p: Path, meta_s: str) -> None:
    import onnx

    model = onnx.load(str(p))
    for e in list(model.metadata_props):
        if e.key == "metadata.json":
            model.metadata_props.remove(e)
    entry = model.metadata_props.add()
    entry.key, entry.value = "metadata.json", meta_s
    onnx.save(model, str(p))


def export(actor: StudentActor, path_stem, metadata: dict | None = None,
           int8: bool = False) -> dict:
    """Write ``<stem>.pt2`` (a ``torch.export`` ExportedProgram), ``<stem>.onnx`` and
    ``<stem>.json`` (the metadata).

    metadata: anything JSON-able the user of the file needs (N, observation layout, action map,
    limits, training config hash, ...); the network's own config (obs_dim, widths, encode) is
    added under ``"network"``.  The metadata is embedded in both files (``extra/metadata.json``
    of the .pt2 archive, ``metadata_props`` of the ONNX model).  Both are made from one
    ExportedProgram (the ONNX file by torch's dynamo exporter, opset 18), so neither goes
    through TorchScript, which torch 2.13 deprecates.  int8: also write ``<stem>_int8.onnx``,
    ONNX Runtime's dynamic int8 quantization of the weights, 7-bit range so that it is right on
    CPUs without VNNI (``hybridrl.quantize``; score it in closed loop before using it).  Returns {"pt2", "onnx", "json"} paths (and "onnx_int8").
    """
    stem = Path(path_stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    meta = {**(metadata or {}), "network": actor.config(), "input": "observation",
            "output": "action", "action_mode": "normalized"}
    meta["provenance"] = provenance()  # this file's, not its source's
    meta_s = json.dumps(meta, sort_keys=True, default=str)
    was_training = actor.training
    actor.eval()
    ep = exported_program(actor)
    pt2, ox, js = (stem.with_suffix(s) for s in (".pt2", ".onnx", ".json"))
    atomic_write(pt2, lambda p: torch.export.save(ep, str(p),
                                                  extra_files={"metadata.json": meta_s}))

    def write_onnx(p):
        with _quiet_export():
            torch.onnx.export(ep, f=str(p), dynamo=True, input_names=["observation"],
                              output_names=["action"], opset_version=18,
                              external_data=False, verbose=False)
        _write_onnx_metadata(p, meta_s)

    atomic_write(ox, write_onnx)
    atomic_write(js, lambda p: p.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str)))
    actor.train(was_training)
    out = {"pt2": str(pt2), "onnx": str(ox), "json": str(js)}
    if int8:
        import logging

        from .quantize import WEIGHT_RANGE, quantize_dynamic_portable

        q = stem.parent / f"{stem.name}_int8.onnx"
        q_meta = json.dumps({**meta, "quantization": "dynamic int8 weights per channel "
                             f"(onnxruntime), {WEIGHT_RANGE}"}, sort_keys=True, default=str)

        def write_q(p):
            level = logging.getLogger().level
            logging.getLogger().setLevel(logging.ERROR)  # its pre-processing advice
            try:
                quantize_dynamic_portable(ox, p)
            finally:
                logging.getLogger().setLevel(level)
            _write_onnx_metadata(p, q_meta)

        atomic_write(q, write_q)
        out["onnx_int8"] = str(q)
    return out


class _FoldedDeterministic(nn.Module):
    """tanh(mu) of a ``StudentActor`` as a deployment graph: the input normalization folded into
    the first linear layer (W' = W / std, b' = b - W' mean, computed in float64) and the head cut
    to its 2N mean rows, so ONNX Runtime runs three fused Gemm nodes for a two-layer trunk
    instead of Sub, Div, three Gemm, Split and Tanh.  The encoding stages (sin/cos, goal error)
    stay in front, unchanged."""

    def __init__(self, actor: StudentActor):
        super().__init__()
        self.actor = StudentActor.from_config(actor.config())
        self.actor.load_state_dict(actor.state_dict())
        lin0 = self.actor.trunk[0]
        with torch.no_grad():
            W, m, sd = lin0.weight.double(), actor.obs_mean.double(), actor.obs_std.double()
            W_f = W / sd
            lin0.weight.copy_(W_f)
            lin0.bias.copy_(lin0.bias.double() - W_f @ m)
        A = actor.act_dim
        head = nn.Linear(actor.head.in_features, A)
        with torch.no_grad():
            head.weight.copy_(actor.head.weight[:A])
            head.bias.copy_(actor.head.bias[:A])
        self.head = head

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.head(self.actor.trunk(self.actor.encode_obs(obs))))


FOLDED_GRAPH = ("input normalization folded into the first linear layer (float64 fold, "
                "stored fp32), head cut to the action mean; same network, same weights")


def export_folded(actor: StudentActor, path, metadata: dict | None = None,
                  source: str | None = None) -> dict:
    """Write ``path`` (an ``.onnx``): the deployment graph of ``actor`` (``_FoldedDeterministic``,
    made by torch's dynamo exporter from a ``torch.export`` program, opset 18), with
    ``metadata`` plus the network config and a ``"variant"`` record embedded.  Its actions
    equal the plain export's to float rounding (the fold reorders the arithmetic), so score it
    in closed loop like any variant.  The file cannot be read back into a ``StudentActor``
    (``actor_from_onnx``): re-export from the plain ``.onnx``.  source: the name of the file the
    actor was read from (recorded).  Returns the variant record."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"variant": "fp32_folded", "weights": "fp32", "graph": FOLDED_GRAPH,
              "runtime": "onnxruntime", **({"source": source} if source else {})}
    meta = {**(metadata or {}), "network": actor.config(), "input": "observation",
            "output": "action", "action_mode": "normalized", "variant": record,
            "provenance": provenance()}
    meta.pop("quantization", None)
    folded = _FoldedDeterministic(actor.eval()).eval()
    batch = torch.export.Dim("B", min=1, max=_MAX_BATCH)

    def write(p):
        with torch.no_grad(), _quiet_export():
            ep = torch.export.export(folded, (torch.zeros(2, actor.obs_dim),),
                                     dynamic_shapes=({0: batch},))
            torch.onnx.export(ep, f=str(p), dynamo=True, input_names=["observation"],
                              output_names=["action"], opset_version=18, external_data=False,
                              verbose=False)
        _write_onnx_metadata(p, json.dumps(meta, sort_keys=True, default=str))

    atomic_write(path, write)
    return record


def actor_from_onnx(path) -> tuple[StudentActor, dict]:
    """Rebuild the ``StudentActor`` of an ONNX export of this module (its weights are the
    named initializers ``actor.*``, its network config is in the embedded metadata).
    -> (actor, metadata).  For re-exporting a file whose checkpoint is gone."""
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    meta = {e.key: e.value for e in model.metadata_props}
    if "metadata.json" not in meta:
        raise ValueError(f"{path} carries no hybridrl metadata (metadata_props['metadata.json'])")
    metadata = json.loads(meta["metadata.json"])
    actor = StudentActor.from_config(metadata["network"])
    sd = {i.name[len("actor."):]: torch.from_numpy(numpy_helper.to_array(i).copy())
          for i in model.graph.initializer if i.name.startswith("actor.")}
    missing, unexpected = actor.load_state_dict(sd, strict=False)
    derived = {"theta_idx", "rest_idx"}  # index buffers, rebuilt from the config
    if set(missing) - derived or unexpected:
        raise ValueError(f"{path}: initializers do not match the network config: missing "
                         f"{sorted(set(missing) - derived)}, unexpected {sorted(unexpected)}")
    return actor.eval(), metadata


POLICY_SUFFIXES = (".pt2", ".onnx", ".json")


class LoadedPolicy:
    """Callable obs [B, D] (torch or numpy) -> action [B, 2N] (torch float32) of an exported
    file; ``metadata`` holds the embedded metadata, ``kind`` is ``"exported_program"`` (.pt2)
    or ``"onnx"``.  TorchScript exports (``.pt``, written before torch deprecated TorchScript)
    are refused with the command that re-exports the ``.onnx`` beside them.

    A *stateful* file (``hybridrl.robust``: inputs observation [B, D] and carry [B, C], outputs
    action and carry_next; ``stateful`` true, ``carry_dim`` C from its metadata) is called as
    ``policy(obs, carry) -> (action, carry_next)`` with ``initial_carry(B)`` (zeros) at reset.

    ONNX files: a batch of one (one decision of one arm) runs through an ``IOBinding`` of
    preallocated [1, D] input and [1, 2N] output buffers (``run_one``), which skips the
    per-call validation, feed dictionary and output allocation of ``InferenceSession.run``
    (about 3 us of a 4.5 us empty call here; ``scripts/bench_policy.py``); other batch sizes use
    ``run``.  The buffers are shared, so ``run_one`` holds a lock: calls from several threads
    are serialized, not mixed.  ``threads``: ONNX Runtime intra-op threads (None: its default),
    with sequential execution; graph optimizations are always all on."""

    def __init__(self, path, threads: int | None = None):
        path = Path(path)
        self.path = path
        self._threads = None if threads is None else int(threads)
        if path.suffix == ".pt2":
            check_pt2_archive(path)
            extra = {"metadata.json": ""}
            with _quiet_export():
                self.program = torch.export.load(str(path), extra_files=extra)
            self.module = self.program.module()
            self.metadata = json.loads(extra["metadata.json"] or "{}")
            self.kind = "exported_program"
            self.stateful = "carry_dim" in self.metadata
        elif path.suffix == ".onnx":
            import onnxruntime as ort

            so = ort.SessionOptions()
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            if threads is not None:
                so.intra_op_num_threads = int(threads)
                so.inter_op_num_threads = 1
                so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            self.session = ort.InferenceSession(str(path), sess_options=so,
                                                providers=["CPUExecutionProvider"])
            meta = self.session.get_modelmeta().custom_metadata_map
            self.metadata = json.loads(meta.get("metadata.json", "{}"))
            self.input_name = self.session.get_inputs()[0].name
            self.kind = "onnx"
            self.stateful = len(self.session.get_inputs()) == 2
            if self.stateful:
                self.carry_name = self.session.get_inputs()[1].name
                self._binding = None
            else:
                self._bind_one()
        else:
            raise ValueError(f"policy file {path} must end in one of {POLICY_SUFFIXES}")
        self.action_mode = self.metadata.get("action_mode", "normalized")
        if self.stateful and not isinstance(self.metadata.get("carry_dim"), int):
            raise ValueError(f"{path} takes (observation, carry) but its metadata gives no "
                             "integer carry_dim")
        self.carry_dim = int(self.metadata["carry_dim"]) if self.stateful else 0

    def initial_carry(self, batch: int) -> torch.Tensor:
        """A stateful policy's carry at reset: zeros [batch, carry_dim] (float32)."""
        if not self.stateful:
            raise ValueError(f"{self.path} is not a stateful policy (no carry)")
        return torch.zeros(int(batch), self.carry_dim)

    def _bind_one(self) -> None:
        """The batch-of-one binding: input [1, D] and output [1, A] numpy buffers bound as
        ``OrtValue``s (which share their memory) to the session's first input and output."""
        import threading

        import onnxruntime as ort

        inp, outp = self.session.get_inputs()[0], self.session.get_outputs()[0]
        net = self.metadata.get("network", {})
        d, a = inp.shape[-1], outp.shape[-1]
        d = d if isinstance(d, int) else net.get("obs_dim")
        a = a if isinstance(a, int) else (2 * int(net["n"]) if "n" in net else None)
        self._binding = self._x1 = self._y1 = None
        if inp.type != "tensor(float)" or outp.type != "tensor(float)" or not d or not a:
            return  # not a float [B, D] -> [B, A] file: every call goes through run
        self._x1 = np.zeros((1, int(d)), np.float32)
        self._y1 = np.zeros((1, int(a)), np.float32)
        b = self.session.io_binding()
        b.bind_ortvalue_input(inp.name, ort.OrtValue.ortvalue_from_numpy(self._x1))
        b.bind_ortvalue_output(outp.name, ort.OrtValue.ortvalue_from_numpy(self._y1))
        self._binding, self._lock = b, threading.Lock()

    def run_one(self, x: np.ndarray) -> np.ndarray:
        """ONNX files: obs [1, D] (numpy, any float dtype) -> action [1, 2N] (a new float32
        array) through the preallocated binding."""
        if self._binding is None or x.shape != self._x1.shape:
            return self.session.run(None, {self.input_name: x.astype(np.float32, copy=False)})[0]
        with self._lock:
            self._x1[...] = x
            self.session.run_with_iobinding(self._binding)
            return self._y1.copy()

    def _call_stateful(self, obs, carry):
        if carry is None:
            raise ValueError(f"{self.path} is a stateful policy: call it as (observation, carry)"
                             " -> (action, carry_next), carry = initial_carry(B) at reset")
        if self.kind != "onnx":
            with torch.no_grad():
                a, c = self.module(torch.as_tensor(obs, dtype=torch.float32),
                                   torch.as_tensor(carry, dtype=torch.float32))
            return a, c
        x = np.asarray(obs.detach().cpu() if isinstance(obs, torch.Tensor) else obs,
                       dtype=np.float32)
        c = np.asarray(carry.detach().cpu() if isinstance(carry, torch.Tensor) else carry,
                       dtype=np.float32)
        if x.ndim == 2 and x.shape[0] == 1 and c.shape == (1, self.carry_dim):
            a, c2 = self.run_one_stateful(x, c)
            return torch.from_numpy(a), torch.from_numpy(c2)
        a, c2 = self.session.run(None, {self.input_name: x, self.carry_name: c})
        return torch.from_numpy(a), torch.from_numpy(c2)

    def run_one_stateful(self, x: np.ndarray, c: np.ndarray):
        """A stateful ONNX file's one decision of one arm: obs [1, D], carry [1, C] (numpy) ->
        (action [1, 2N], carry_next [1, C]) (new float32 arrays), through a second session whose
        batch dimension is fixed at 1 (``add_free_dimension_override_by_name``: static shapes,
        so ONNX Runtime plans each node's buffer once) and preallocated, bound buffers."""
        import threading

        import onnxruntime as ort

        if self._binding is None:
            so = ort.SessionOptions()
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            so.intra_op_num_threads = self._threads if self._threads is not None else 1
            so.inter_op_num_threads = 1
            so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            for i in self.session.get_inputs():
                if isinstance(i.shape[0], str):
                    so.add_free_dimension_override_by_name(i.shape[0], 1)
            one = ort.InferenceSession(str(self.path), sess_options=so,
                                       providers=["CPUExecutionProvider"])
            outs = one.get_outputs()
            self._x1 = np.zeros((1, x.shape[1]), np.float32)
            self._c1 = np.zeros((1, self.carry_dim), np.float32)
            self._y1 = np.zeros((1, outs[0].shape[-1]), np.float32)
            self._c1n = np.zeros((1, self.carry_dim), np.float32)
            b = one.io_binding()
            b.bind_ortvalue_input(self.input_name, ort.OrtValue.ortvalue_from_numpy(self._x1))
            b.bind_ortvalue_input(self.carry_name, ort.OrtValue.ortvalue_from_numpy(self._c1))
            b.bind_ortvalue_output(outs[0].name, ort.OrtValue.ortvalue_from_numpy(self._y1))
            b.bind_ortvalue_output(outs[1].name, ort.OrtValue.ortvalue_from_numpy(self._c1n))
            self._one, self._binding, self._lock = one, b, threading.Lock()
        with self._lock:
            self._x1[...] = x
            self._c1[...] = c
            self._one.run_with_iobinding(self._binding)
            return self._y1.copy(), self._c1n.copy()

    def __call__(self, obs, carry=None):
        """obs [B, D] -> action [B, 2N]; a stateful policy (``stateful``): (obs, carry [B, C])
        -> (action, carry_next)."""
        if self.stateful:
            return self._call_stateful(obs, carry)
        if self.kind != "onnx":
            with torch.no_grad():
                return self.module(torch.as_tensor(obs, dtype=torch.float32))
        if isinstance(obs, torch.Tensor):  # a CPU tensor without grad shares its memory
            x = obs.numpy() if obs.device.type == "cpu" and not obs.requires_grad \
                else obs.detach().cpu().numpy()
        else:
            x = np.asarray(obs)
        if x.ndim == 2 and x.shape[0] == 1:
            return torch.from_numpy(self.run_one(x))
        out = self.session.run(None, {self.input_name: x.astype(np.float32, copy=False)})[0]
        return torch.from_numpy(out)


def load_policy(path, threads: int | None = None) -> LoadedPolicy:
    """Load an exported ``.pt2`` or ``.onnx`` (or a ``.json`` sidecar: its ``.pt2``, else its
    ``.onnx``)."""
    path = Path(path)
    if path.suffix == ".json":
        cands = [path.with_suffix(s) for s in (".pt2", ".onnx")]
        path = next((c for c in cands if c.exists()), cands[0])
    if path.suffix == ".pt":
        raise ValueError(f"policy file {path}: .pt is a training checkpoint or a TorchScript export "
                         f"(no longer read); export it with scripts/export.py checkpoint={path} "
                         f"or policy={path.with_suffix('.onnx')}, then load the .pt2 or .onnx")
    if path.suffix not in POLICY_SUFFIXES:
        raise ValueError(f"policy file {path} must end in one of {POLICY_SUFFIXES}")
    if not path.exists():
        raise FileNotFoundError(f"no exported policy at {path}")
    return LoadedPolicy(path, threads)


__all__ = ["ENCODINGS", "FOLDED_GRAPH", "POLICY_SUFFIXES", "LoadedPolicy", "StudentActor",
           "UnsafePolicyFile", "actor_from_onnx", "check_pt2_archive", "config_hash", "export",
           "export_folded", "exported_program", "load_checkpoint", "load_policy",
           "save_checkpoint"]
