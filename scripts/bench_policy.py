"""Single-decision latency of the student on one thread: torch eager, torch.export, ONNX Runtime.

    python scripts/bench_policy.py                       # N=2 [256, 256] and N=3 [1024]*3
    python scripts/bench_policy.py arm=n3 widths=[1024,1024,1024] encode=sincos repeats=5000
    python scripts/bench_policy.py policy=models/n2_student.onnx  # an export: its .pt2, .onnx
                                                                  # and every <stem>_*.onnx variant

    python scripts/bench_policy.py policy=models/n2_dagger_student.onnx repeats=9000 rounds=30 \
        aoti=true out=/tmp/bench.json                             # + AOTInductor, JSON file
    python scripts/bench_policy.py policy=models/n2_robust_student.onnx  # a robust (stateful)
        # export: one decision, observer and safety layer included, against its step-observer
        # reference file, the numba runtime and the MPC teacher's decision (bench_robust)

Each figure is the median over ``repeats`` calls of one observation [1, D] (after ``warmup``
calls), in microseconds, on one thread: for a network shape, torch eager, the torch.export
program, ONNX Runtime and its dynamic int8 quantization (``onnx_int8_us``, with its largest
action difference on 256 random observations); for an export, every file of it (median and
p95, ``bench_files``), interleaved over ``rounds`` rounds (default 30), with ratios to the float
``.onnx`` file, ONNX Runtime's per-call floor (a model of one Identity node), the float
file's arithmetic in numpy and, with ``aoti=true``, the ``.pt2`` compiled by AOTInductor (for
reference only: ``load_policy`` does not load compiled code).  Targets (issue 13): N = 2
<= 10 us, N = 3 [1024]*3 <= 0.1 ms (paper, i7-12700K: 0.18 and 0.32 ms).  A variant counts only
with its closed-loop success (``scripts/quantize.py``).  Prints a table (stderr, for an export)
and JSON: one line per configuration, the last line a JSON object with all of them.  ``out``
(with ``policy``): a JSON file as well (a committed one only with ``overwrite=true``).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from hybridrl.cli import run_main
from hybridrl.cli.args import (ARMS_ANY, arm, arm_n, creatable, existing_file, key, parse,
                               refuse_committed)
from hybridrl.config import ConfigError
from hybridrl.sysinfo import cpu_info
from hybridrl.timing import median_p95

TARGET_US = {2: 10.0, 3: 100.0}  # issue 13's goals (the paper: 180 and 320 us)
# issue 21: one decision of a robust (stateful) policy, observer included
TARGET_ROBUST_US = {2: 30.0, 3: 100.0}
# the robust policy's two per-decision figures: the whole decision (the observer's model step
# included), and its latency, observation in to action out, with the model step computed ahead
# by ``prepare`` after the previous action went out (same result; hybridrl.robust)
STEP = "FastRobustPolicy.step (whole decision)"
STEP_AHEAD = "FastRobustPolicy.step after prepare (latency: observation to action)"


def _median_us(fn, x, repeats, warmup):
    return _stats_us(fn, x, repeats, warmup)["median_us"]


def bench(actor, stem, repeats, warmup, meta):
    import onnxruntime as ort

    from hybridrl.policy import export, load_policy

    paths = export(actor, stem, meta, int8=True)
    x = torch.randn(1, actor.obs_dim)
    actor.eval()

    def eager(o):
        with torch.inference_mode():
            return actor(o)

    prog = load_policy(paths["pt2"]).module  # the torch.export program, as loaded

    def program(o):
        with torch.inference_mode():
            return prog(o)

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    sess = ort.InferenceSession(paths["onnx"], sess_options=so, providers=["CPUExecutionProvider"])
    xn = x.numpy()

    def onnx(o):
        return sess.run(None, {"observation": o})[0]

    sq = ort.InferenceSession(paths["onnx_int8"], sess_options=so,
                              providers=["CPUExecutionProvider"])
    xb = torch.randn(256, actor.obs_dim).numpy()
    gap = float(np.abs(sq.run(None, {"observation": xb})[0]
                       - sess.run(None, {"observation": xb})[0]).max())
    out = {"eager_us": _median_us(eager, x, repeats, warmup),
           "exported_program_us": _median_us(program, x, repeats, warmup),
           "onnx_us": _median_us(onnx, xn, repeats, warmup),
           "onnx_int8_us": _median_us(lambda o: sq.run(None, {"observation": o})[0], xn, repeats,
                                      warmup),
           "int8_max_action_diff": gap}
    return out


def _stats_us(fn, x, repeats, warmup) -> dict:
    return median_p95(_samples_ns(lambda: fn(x), repeats, warmup), 1e3, "us")


def _samples_ns(fn, repeats, warmup, pre=None) -> np.ndarray:
    """ns of ``repeats`` calls fn() after ``warmup`` calls; ``pre()`` (untimed) before each."""
    for _ in range(warmup):
        if pre is not None:
            pre()
        fn()
    ts = np.empty(repeats)
    for i in range(repeats):
        if pre is not None:
            pre()
        t0 = time.perf_counter_ns()
        fn()
        ts[i] = time.perf_counter_ns() - t0
    return ts


def _identity_onnx(path: Path, d: int) -> Path:
    """An ONNX model [B, d] -> [B, d], one Identity node: ONNX Runtime's per-call floor."""
    import onnx
    from onnx import TensorProto, helper

    io = [helper.make_tensor_value_info(k, TensorProto.FLOAT, ["B", d])
          for k in ("observation", "action")]
    g = helper.make_graph([helper.make_node("Identity", ["observation"], ["action"])],
                          "identity", io[:1], io[1:])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    onnx.save(m, str(path))
    return path


def _numpy_forward(onnx_path: Path):
    """obs [1, D] -> action [1, 2N] in numpy (OpenBLAS) from the export's weights, the
    normalization folded into the first layer and the head cut to mu, into preallocated
    buffers: a reference for the cost of the arithmetic itself (encode="none" students)."""
    from hybridrl.policy import actor_from_onnx

    actor, _ = actor_from_onnx(onnx_path)
    if actor.encode != "none" or actor.goal_error:
        return None
    lin = [m for m in actor.trunk if isinstance(m, torch.nn.Linear)] + [actor.head]
    Ws = [m.weight.detach().double().numpy() for m in lin]
    bs = [m.bias.detach().double().numpy() for m in lin]
    mean, std = actor.obs_mean.double().numpy(), actor.obs_std.double().numpy()
    Ws[0], bs[0] = Ws[0] / std, bs[0] - (Ws[0] / std) @ mean
    Ws[-1], bs[-1] = Ws[-1][:actor.act_dim], bs[-1][:actor.act_dim]
    Wt = [np.ascontiguousarray(W.T, np.float32) for W in Ws]
    bs = [b.astype(np.float32) for b in bs]
    hs = [np.empty((1, W.shape[1]), np.float32) for W in Wt]
    relu = actor.activation == "relu"

    def fwd(x):
        h = x
        for i, (W, b, out) in enumerate(zip(Wt, bs, hs)):
            np.matmul(h, W, out=out)
            out += b
            if i < len(Wt) - 1:
                np.maximum(out, 0, out=out) if relu else np.tanh(out, out=out)
            h = out
        return np.tanh(h)

    return fwd if actor.activation in ("relu", "tanh") else None


def _aoti_runner(pt2: Path, tmp: Path):
    """AOTInductor: the .pt2's ExportedProgram compiled ahead of time into a package holding a
    native library (``torch._inductor.aoti_compile_and_package``), loaded by
    ``aoti_load_package``.  For timing only: such a package is compiled code, which
    ``load_policy`` never loads (``check_pt2_archive`` refuses it).  -> (runner, compile s)."""
    import contextlib
    import io
    import warnings

    from hybridrl.policy import load_policy

    ep = load_policy(pt2).program
    t0 = time.perf_counter()
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        pkg = torch._inductor.aoti_compile_and_package(ep, package_path=str(tmp / "aoti.pt2"))
    return torch._inductor.aoti_load_package(pkg), time.perf_counter() - t0


def bench_files(path: Path, repeats: int, warmup: int, rounds: int = 30, aoti: bool = False,
                progress=None) -> dict:
    """Median and p95 of every file of an export on one thread: the ``.pt2`` program, the
    ``.onnx`` file and each ONNX file beside it whose name extends the stem (``<stem>_*.onnx``:
    the variants of ``scripts/quantize.py``, a smaller student exported as ``<stem>_small``),
    on the same observation [1, D], interleaved: ``rounds`` rounds, each timing every entry
    for ``repeats // rounds`` calls (after ``warmup`` calls in the first round, 20 later), so
    that a burst of load from another process hits all of them alike; the figures pool all
    rounds (``round_medians_us`` per round).

    ONNX files are timed three ways: ``LoadedPolicy.run_one`` (the bound batch-of-one call,
    numpy in and out: the decision's cost, ``median_us``), the same through ``LoadedPolicy``'s
    torch call (``torch_call``) and a plain ``InferenceSession.run`` with a feed dict
    (``session_run``).  Floors and references: an ONNX model of one Identity node
    (ONNX Runtime's per-call cost), the float file's arithmetic in numpy, and (``aoti``) the
    .pt2 compiled by AOTInductor (not loadable by ``load_policy``: compiled code)."""
    import onnxruntime as ort

    from hybridrl.fast_policy import FastPolicy
    from hybridrl.policy import load_policy

    path = Path(path)
    stem = path.with_suffix("")
    meta = load_policy(path).metadata
    D, n = int(meta["network"]["obs_dim"]), int(meta["network"]["n"])
    x = torch.randn(1, D, generator=torch.Generator().manual_seed(0))
    xn = x.numpy()
    files = [stem.with_suffix(".pt2"), stem.with_suffix(".onnx"),
             *sorted(stem.parent.glob(f"{stem.name}_*.onnx"))]
    entries, info = {}, {}  # name -> fn(); name -> description
    for f in files:
        if not f.exists():
            continue
        lp = load_policy(f, threads=1)
        q = (lp.metadata.get("quantization") or lp.metadata.get("variant") or {}).get("variant")
        info[f.name] = {"kind": lp.kind, "widths": lp.metadata["network"]["widths"],
                        "variant": q}
        if lp.kind == "onnx":
            sess, name = lp.session, lp.input_name
            entries[f.name] = lambda lp=lp: lp.run_one(xn)
            entries[f"{f.name} torch_call"] = lambda lp=lp: lp(x)
            entries[f"{f.name} session_run"] = lambda s=sess, k=name: s.run(None, {k: xn})[0]
            if q is None:  # a float file: also as one compiled call (hybridrl.fast_policy)
                try:
                    fp = FastPolicy(f)
                except (ValueError, KeyError):  # not a network it runs (folded, goal_error)
                    fp = None
                if fp is not None:
                    x64 = xn[0].astype(np.float64)
                    # the largest action difference on 256 observations of a fifth of x's
                    # scale (x itself saturates every action of these students at +-1, where
                    # any two forward passes agree)
                    X = 0.2 * torch.randn(256, D, generator=torch.Generator().manual_seed(1))
                    info[f.name]["fast_max_action_diff"] = max(float(np.abs(
                        fp.step(xi.astype(np.float64)) - lp.run_one(xi[None])[0]).max())
                        for xi in X.numpy())
                    entries[f"{f.name} fast"] = lambda fp=fp: fp.step(x64)
        else:
            prog = lp.module

            def program(prog=prog):
                with torch.inference_mode():
                    return prog(x)
            entries[f.name] = program
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = 1, 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        ident = ort.InferenceSession(str(_identity_onnx(tmp / "identity.onnx", D)),
                                     sess_options=so, providers=["CPUExecutionProvider"])
        xb, yb = np.zeros((1, D), np.float32), np.zeros((1, D), np.float32)
        bind = ident.io_binding()
        bind.bind_ortvalue_input("observation", ort.OrtValue.ortvalue_from_numpy(xb))
        bind.bind_ortvalue_output("action", ort.OrtValue.ortvalue_from_numpy(yb))

        def ident_bound():
            xb[...] = xn
            ident.run_with_iobinding(bind)
            return yb.copy()
        entries["floor: identity ONNX, bound"] = ident_bound
        entries["floor: identity ONNX, session_run"] = lambda: ident.run(None, {"observation": xn})
        fwd = _numpy_forward(stem.with_suffix(".onnx")) if stem.with_suffix(".onnx").exists() \
            else None
        if fwd is not None:
            ref = load_policy(stem.with_suffix(".onnx"))(xn).numpy()
            info["numpy_diff"] = float(np.abs(fwd(xn) - ref).max())
            entries[f"reference: numpy forward of {stem.name}.onnx"] = lambda: fwd(xn)
        if aoti and stem.with_suffix(".pt2").exists():
            runner, secs = _aoti_runner(stem.with_suffix(".pt2"), tmp)
            info["aoti_compile_seconds"] = secs

            def aoti_call():
                with torch.inference_mode():
                    return runner(x)
            entries[f"reference: AOTInductor package of {stem.name}.pt2"] = aoti_call
        per = max(1, repeats // rounds)
        samples = {k: [] for k in entries}
        round_medians = {k: [] for k in entries}
        for i in range(rounds):
            for k, fn in entries.items():  # the first round warms up; later ones re-warm
                ts = _samples_ns(fn, per, warmup if i == 0 else min(warmup, 20))
                samples[k].append(ts)
                round_medians[k].append(float(np.median(ts) / 1e3))
                if progress is not None:
                    progress(1)
    out = {"policy": str(path), "n": n, "widths": meta["network"]["widths"], "threads": 1,
           "repeats": per * rounds, "rounds": rounds, "files": {}, "floors": {}}
    base = samples.get(stem.with_suffix(".onnx").name)
    base_med = float(np.median(np.concatenate(base)) / 1e3) if base else None
    for k in entries:
        ts = np.concatenate(samples[k])
        r = {**median_p95(ts, 1e3, "us"), "round_medians_us": round_medians[k]}
        if base_med:
            r["speedup_vs_float_onnx"] = base_med / r["median_us"]
        fname = k.split(" ")[0]
        if k in info:
            out["files"][k] = {**info[k], **r}
        elif fname in out["files"]:
            out["files"][fname][k.split(" ", 1)[1]] = r
        else:
            out["floors"][k] = r
    for k in ("numpy_diff", "aoti_compile_seconds"):
        if k in info:
            out[k] = info[k]
    # a file's cost: its fastest way to run (ONNX Runtime's bound call, or FastPolicy's one
    # compiled call with the same weights)
    for r in out["files"].values():
        r["best_way"], r["best_us"] = min(
            [("onnx run_one", r["median_us"])]
            + ([("FastPolicy (numba)", r["fast"]["median_us"])] if "fast" in r else []),
            key=lambda t: t[1])
    best = min(r["best_us"] for r in out["files"].values())
    out.update(target_us=TARGET_US.get(n), best_us=best,
               best_file=min(out["files"], key=lambda f: out["files"][f]["best_us"]),
               meets_target=TARGET_US.get(n) is None or best <= TARGET_US[n],
               load_avg=list(os.getloadavg()))
    return out


def _teacher_decisions_us(n: int, task: str, steps: int = 120) -> dict:
    """The MPC teacher along one episode of one arm under 0.25 kg, steps 20 on: its whole
    decision (``TeacherPolicy.act``: observer, estimator, the outer QP and the pressure loop;
    the goal's IK at reset, untimed) and its outer QP solve alone (``StageQP.solve``, the
    MPC's ``solve_times``), median and p95 each."""
    from hybridrl.config import teacher_config
    from hybridrl.envs import GOAL_SAMPLERS, HybridArmEnv
    from hybridrl.plant import presets
    from hybridrl.teachers.goal_teacher import make_teacher_policy

    p = presets(n)
    pol = make_teacher_policy(p, teacher_config({"name": "mpc"}), task)
    env = HybridArmEnv(p.replace(payload=0.25), batch_size=1, seed=0,
                       goal_sampler=GOAL_SAMPLERS[task](p))
    td = env.reset()
    pol.reset(td)
    ts, solves = [], []
    for k in range(steps):
        before = len(pol.controller.solve_times)
        t0 = time.perf_counter_ns()
        a = pol.act(td)
        ts.append(time.perf_counter_ns() - t0)
        if k >= 20:
            solves += pol.controller.solve_times[before:]
        td = td.clone()
        td["action"] = a
        td = env.step(td)["next"]
    return {**median_p95(np.array(ts[20:], dtype=np.float64), 1e3, "us"), "calls": steps - 20,
            "qp_solve": {**median_p95(np.array(solves) * 1e6, 1.0, "us"), "calls": len(solves)}}


def bench_robust(path: Path, repeats: int, warmup: int, rounds: int = 30,
                 progress=None, reference: Path | None = None) -> dict:
    """One decision of a robust export (``hybridrl.robust`` / ``hybridrl.robust_graph``:
    observation and carry in, action and carry out) on one thread, observer and safety layer
    included, at a state of a real episode (the arm under 0.25 kg, 40 steps in, the carry
    valid so that the observer runs), interleaved over ``rounds`` rounds as ``bench_files``:

    * the file's ONNX graph as a robot runs one arm (``LoadedPolicy.run_one_stateful``: batch
      fixed at 1, bound buffers) and through a plain ``session.run``; its ``.pt2`` program;
    * ``reference`` (default: ``<stem>_step.onnx`` beside it, the step-observer file of the same
      student): its graph (``session.run``), its ``.pt2`` and ``FastRobustPolicy.step`` (the
      numba runtime of the step observer, whole decision and after ``prepare``);
    * the student's folded graph alone (ONNX Runtime, bound);
    * the MPC teacher's decision along an episode of its own (``_teacher_decisions_us``).
    Node counts of each graph (as written and as ONNX Runtime optimizes it) are recorded."""
    import onnx
    import onnxruntime as ort

    from hybridrl.envs import HybridArmEnv
    from hybridrl.plant import presets
    from hybridrl.policy import export_folded, load_policy
    from hybridrl.robust import FastRobustPolicy, student_from_robust_onnx

    path = Path(path)
    stem = path.with_suffix("")
    lp = load_policy(stem.with_suffix(".onnx"), threads=1)
    meta = lp.metadata
    n = int(meta["N"])
    env = HybridArmEnv(presets(n).replace(payload=0.25), batch_size=1, seed=0,
                       **meta["obs_options"])
    td = env.reset()
    c = lp.initial_carry(1)
    for _ in range(40):  # a state of a real episode, the observer estimating the load
        a, c = lp(td["observation"], c)
        td = td.clone()
        td["action"] = a
        td = env.step(td)["next"]
    obs = td["observation"].numpy()
    carry32 = c.numpy().astype(np.float32)
    xt, ct = torch.from_numpy(obs), torch.from_numpy(carry32)
    lp.run_one_stateful(obs, carry32)

    def nodes(f):
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3  # (its note that an optimized file is CPU-specific)
        with tempfile.TemporaryDirectory() as tmp:
            so.optimized_model_filepath = str(Path(tmp) / "opt.onnx")
            ort.InferenceSession(str(f), so, providers=["CPUExecutionProvider"])
            opt = len(onnx.load(so.optimized_model_filepath).graph.node)
        return {"nodes": len(onnx.load(str(f)).graph.node), "nodes_optimized": opt}

    graphs = {stem.name: nodes(stem.with_suffix(".onnx"))}
    name = f"{stem.name}.onnx"
    entries = {f"{name} (one arm: batch 1, bound)": lambda: lp.run_one_stateful(obs, carry32),
               f"{name} session_run": lambda: lp.session.run(
                   None, {"observation": obs, "carry": carry32})}
    pres = {}
    tmp = tempfile.TemporaryDirectory()
    actor, _ = student_from_robust_onnx(stem.with_suffix(".onnx"))
    folded = Path(tmp.name) / "student_folded.onnx"
    export_folded(actor, folded)
    sp = load_policy(folded, threads=1)
    d_s = int(meta["robust"]["student_obs_dim"])
    entries["reference: the student's folded graph alone (ONNX Runtime)"] = \
        lambda: sp.run_one(obs[:, :d_s])
    if stem.with_suffix(".pt2").exists():
        prog = load_policy(stem.with_suffix(".pt2")).module

        def program():
            with torch.inference_mode():
                return prog(xt, ct)
        entries[f"{stem.name}.pt2"] = program
    ref = Path(reference) if reference is not None else stem.parent / f"{stem.name}_step.onnx"
    fast_diff = None
    if ref.exists():
        rstem = ref.with_suffix("")
        graphs[rstem.name] = nodes(ref)
        rlp = load_policy(ref, threads=1)
        fast = FastRobustPolicy(ref, threads=1)
        rc = fast.initial_carry(1).numpy()[0]
        td2 = env.reset()
        for _ in range(40):
            a2, rc = fast.step(td2["observation"][0].numpy(), rc)
            td2 = td2.clone()
            td2["action"] = torch.from_numpy(a2)[None]
            td2 = env.step(td2)["next"]
        robs = td2["observation"].numpy()
        rc32 = rc[None].astype(np.float32)
        o64 = np.ascontiguousarray(robs[0], dtype=np.float64)
        fast_diff = float(np.abs(rlp(torch.from_numpy(robs), torch.from_numpy(rc32))[0].numpy()[0]
                                 - fast.step(o64, rc)[0]).max())
        entries[f"reference {rstem.name}.onnx session_run"] = lambda: rlp.session.run(
            None, {"observation": robs, "carry": rc32})
        entries[f"reference {STEP}"] = lambda: fast.step(o64, rc)
        entries[f"reference {STEP_AHEAD}"] = lambda: fast.step(o64, rc)
        pres[f"reference {STEP_AHEAD}"] = lambda: fast.prepare(rc)
        if rstem.with_suffix(".pt2").exists():
            rprog = load_policy(rstem.with_suffix(".pt2")).module
            rx, rcc = torch.from_numpy(robs), torch.from_numpy(rc32)

            def rprogram():
                with torch.inference_mode():
                    return rprog(rx, rcc)
            entries[f"reference {rstem.name}.pt2"] = rprogram
    per = max(1, repeats // rounds)
    samples = {k: [] for k in entries}
    for i in range(rounds):
        for k, fn in entries.items():
            slow = "reference" in k and ("_step.onnx" in k or ".pt2" in k) or k.endswith(".pt2")
            m = max(3, per // 100) if slow else per  # the slow files: a few calls per round
            samples[k].append(_samples_ns(fn, m, warmup if i == 0 else min(warmup, 20),
                                          pres.get(k)))
            if progress is not None:
                progress(1)
    teacher = _teacher_decisions_us(n, meta.get("task") or "raw")
    out = {"policy": str(path), "n": n, "threads": 1, "rounds": rounds,
           "carry_dim": int(meta["carry_dim"]), "student": meta["robust"]["student"],
           "observer": meta["robust"].get("observer", "step"),
           "safety": bool(meta["robust"].get("safety", False)), "graphs": graphs,
           "reference": str(ref) if ref.exists() else None,
           "reference_fast_vs_onnx_max_action_diff": fast_diff, "entries": {},
           "teacher_decision": teacher}
    for k, ts in samples.items():
        ts = np.concatenate(ts)
        out["entries"][k] = {**median_p95(ts, 1e3, "us"), "calls": len(ts)}
    one = out["entries"][f"{name} (one arm: batch 1, bound)"]["median_us"]
    target = TARGET_ROBUST_US.get(n, 1e18)
    ratios = {"teacher_decision / onnx": teacher["median_us"] / one,
              "teacher_qp_solve / onnx": teacher["qp_solve"]["median_us"] / one}
    for k in (f"reference {ref.with_suffix('').name}.pt2", f"reference {ref.with_suffix('').name}"
              ".onnx session_run"):
        if k in out["entries"] and f"{stem.name}.pt2" in out["entries"]:
            mine = out["entries"][f"{stem.name}.pt2" if k.endswith(".pt2") else
                                  f"{name} session_run"]["median_us"]
            ratios[f"{k} / this file's"] = out["entries"][k]["median_us"] / mine
    out.update(target_us=TARGET_ROBUST_US.get(n), onnx_us=one, meets_target=one <= target,
               faster_than_teacher=one < teacher["median_us"],
               faster_than_teacher_qp_solve=one < teacher["qp_solve"]["median_us"], ratios=ratios,
               load_avg=list(os.getloadavg()))
    tmp.cleanup()
    return out


def _print_files(r: dict) -> None:
    """The table of ``bench_files``'s result, on stderr."""
    print(f"{'file / entry':<58}{'median us':>10}{'p95 us':>9}{'x float':>8}", file=sys.stderr)

    def line(name, v):
        x = v.get("speedup_vs_float_onnx")
        print(f"{name:<58}{v['median_us']:>10.2f}{v['p95_us']:>9.2f}"
              f"{(f'{x:.2f}' if x else '-'):>8}", file=sys.stderr)
    for f, v in r["files"].items():
        line(f"{f} {v['widths']}", v)
        for k in ("torch_call", "session_run", "fast"):
            if k in v:
                line(f"  {k}", v[k])
    for k, v in r["floors"].items():
        line(k, v)
    print(f"load average {r['load_avg']}; best {r['best_file']} {r['best_us']:.2f} us, target "
          f"{r['target_us']} us: {'met' if r['meets_target'] else 'not met'}", file=sys.stderr)


@dataclass
class Keys:
    policy: Optional[str] = key(check=existing_file, null="fresh networks of the shapes below",
                                default=None, allowed="an export (its files are timed) or a "
                                "training checkpoint under checkpoints/")
    arm: Optional[str] = arm(None, ARMS_ANY, null="N=2 [256,256] and N=3 [1024]*3")
    widths: Optional[list[int]] = key(length=(1, None), ge=1, null="with arm: needed",
                                      default=None)
    encode: str = key(choices=("none", "sincos"), default="none")
    repeats: int = key(ge=1, default=3000)
    warmup: int = key(ge=0, default=300)
    rounds: int = key(ge=1, default=30)  # interleaved rounds over an export's files
    aoti: bool = key(default=False)  # an export's .pt2 compiled by AOTInductor (reference)
    # a robust export's step-observer reference file (default: <stem>_step.onnx beside it)
    reference: Optional[str] = key(check=existing_file, null="<stem>_step.onnx if present",
                                   default=None)
    out: Optional[str] = key(check=creatable, null="no file", default=None)
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    if (a["arm"] is None) != (a["widths"] is None):
        raise ConfigError("arm, widths: give both or neither (a network of that shape; "
                          "neither: N=2 [256,256] and N=3 [1024]*3)")
    if a["out"] is not None and a["policy"] is None:
        raise ConfigError(f"out={a['out']!r}: only with policy=<an export>")
    refuse_committed(a, "out", a["out"])


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse("bench_policy.py", Keys, argv, __doc__, _check)
    if args is None:
        return
    torch.set_num_threads(1)
    repeats, warmup = args["repeats"], args["warmup"]
    from hybridrl.plant.params import presets
    from hybridrl.policy import StudentActor, load_checkpoint

    configs = []
    if args["policy"] is not None:
        p = Path(args["policy"])
        if "checkpoints" in p.parts:  # a training checkpoint: export it and bench all three
            actor, _ = load_checkpoint(p)
            configs.append((actor.n, actor))
        else:  # an exported file: bench the files themselves (no eager module)
            from tqdm import tqdm

            rounds, aoti = args["rounds"], args["aoti"]
            from hybridrl.policy import load_policy

            stateful = load_policy(p).stateful
            with tqdm(desc="bench_policy rounds x entries", unit="entry", file=sys.stderr,
                      mininterval=2.0) as bar:
                if stateful:  # a robust export: one decision, observer included
                    r = bench_robust(p, repeats, warmup, rounds, progress=bar.update,
                                     reference=args["reference"])
                else:
                    r = bench_files(p, repeats, warmup, rounds, aoti, progress=bar.update)
            if stateful:
                for k, v in r["entries"].items():
                    print(f"{k:<72}{v['median_us']:>10.2f}{v['p95_us']:>10.2f} us", file=sys.stderr)
                td_ = r["teacher_decision"]
                print(f"{'the MPC teacher decision':<72}{td_['median_us']:>10.2f}"
                      f"{td_['p95_us']:>10.2f} us", file=sys.stderr)
                print(f"{'  its outer QP solve':<72}{td_['qp_solve']['median_us']:>10.2f}"
                      f"{td_['qp_solve']['p95_us']:>10.2f} us", file=sys.stderr)
                print(f"graphs {r['graphs']}; ratios {r['ratios']}; one arm {r['onnx_us']:.2f} "
                      f"us, target {r['target_us']} us: "
                      f"{'met' if r['meets_target'] else 'not met'}", file=sys.stderr)
            else:
                _print_files(r)
            out = {"bench_policy": [r], "command": "python scripts/bench_policy.py "
                   + " ".join(argv), "cpu": cpu_info()}
            if args["out"]:
                Path(args["out"]).write_text(json.dumps(out, indent=1) + "\n")
            print(json.dumps(out))
            return
    else:
        specs = [(arm_n(args["arm"]), args["widths"], args["encode"])] if args["arm"] else \
            [(2, [256, 256], "none"), (3, [1024, 1024, 1024], "sincos")]
        for n, widths, enc in specs:
            D = 4 * n + 6
            actor = StudentActor(D, n, widths, enc)
            configs.append((n, actor))
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for n, actor in configs:
            r = bench(actor, Path(tmp) / f"bench_n{n}", repeats, warmup,
                      {"N": n, "limits": {"tau_max": presets(n).tau_max}})
            r = {"n": n, "widths": actor.widths, "encode": actor.encode, "obs_dim": actor.obs_dim,
                 "threads": 1, "repeats": repeats, **r, "target_us": TARGET_US.get(n),
                 "best_float_us": min(r[k] for k in ("eager_us", "exported_program_us", "onnx_us")),
                 "best_us": min(v for k, v in r.items() if k.endswith("_us"))}
            r["meets_target"] = r["target_us"] is None or r["best_us"] < r["target_us"]
            r["float_meets_target"] = r["target_us"] is None or r["best_float_us"] < r["target_us"]
            results.append(r)
            print(json.dumps(r), flush=True)
    print(json.dumps({"bench_policy": results, "cpu": cpu_info()}))


if __name__ == "__main__":
    run_main(main)
