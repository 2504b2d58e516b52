"""Single-decision latency of the student on one thread: torch eager, torch.export, ONNX Runtime.

    python scripts/bench_policy.py                       # N=2 [256, 256] and N=3 [1024]*3
    python scripts/bench_policy.py n=3 widths=1024,1024,1024 encode=sincos repeats=5000
    python scripts/bench_policy.py policy=models/n2_student.onnx  # an export: its .pt2, .onnx
                                                                  # and every <stem>_*.onnx variant

Each figure is the median over ``repeats`` calls of one observation [1, D] (after ``warmup``
calls), in microseconds, on one thread: for a network shape, torch eager, the torch.export
program, ONNX Runtime and its dynamic int8 quantization (``onnx_int8_us``, with its largest
action difference on 256 random observations); for an export, every file of it (median and
p95).  Targets (issue 13): N = 2 <= 10 us, N = 3 [1024]*3 <= 0.1 ms (paper, i7-12700K: 0.18 and
0.32 ms).  A quantized file counts only with its closed-loop success (``scripts/quantize.py``).
Prints one JSON line per configuration, the last line a JSON object with all of them.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TARGET_US = {2: 10.0, 3: 100.0}  # issue 13's goals (the paper: 180 and 320 us)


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
    for _ in range(warmup):
        fn(x)
    ts = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        fn(x)
        ts[i] = time.perf_counter_ns() - t0
    return {"median_us": float(np.median(ts) / 1e3), "p95_us": float(np.percentile(ts, 95) / 1e3)}


def bench_files(path: Path, repeats: int, warmup: int) -> dict:
    """Median and p95 of every file of an export on one thread: the ``.pt2`` program, the
    ``.onnx`` file and each variant beside it (``<stem>_*.onnx``, e.g. the quantized ones of
    ``scripts/quantize.py``), on the same observation [1, D]."""
    from hybridrl.policy import load_policy

    path = Path(path)
    stem = path.with_suffix("")
    meta = load_policy(path).metadata
    D, n = int(meta["network"]["obs_dim"]), int(meta["network"]["n"])
    x = torch.randn(1, D)
    out = {"policy": str(path), "n": n, "widths": meta["network"]["widths"], "threads": 1,
           "repeats": repeats, "files": {}}
    files = [stem.with_suffix(".pt2"), stem.with_suffix(".onnx"),
             *sorted(stem.parent.glob(f"{stem.name}_*.onnx"))]
    for f in files:
        if not f.exists():
            continue
        lp = load_policy(f, threads=1)
        if lp.kind == "onnx":
            sess, name = lp.session, lp.input_name
            r = _stats_us(lambda o: sess.run(None, {name: o})[0], x.numpy(), repeats, warmup)
        else:
            prog = lp.module

            def program(o):
                with torch.inference_mode():
                    return prog(o)
            r = _stats_us(program, x, repeats, warmup)
        r["kind"] = lp.kind
        r["quantization"] = (lp.metadata.get("quantization") or {}).get("variant")
        out["files"][f.name] = r
    best = min(r["median_us"] for r in out["files"].values())
    out.update(target_us=TARGET_US.get(n), best_us=best,
               meets_target=TARGET_US.get(n) is None or best < TARGET_US[n])
    return out


def main(argv):
    args = dict(a.split("=", 1) for a in argv)
    torch.set_num_threads(1)
    repeats, warmup = int(args.get("repeats", 3000)), int(args.get("warmup", 300))
    from hybridrl.plant.params import presets
    from hybridrl.policy import StudentActor, load_checkpoint

    configs = []
    if "policy" in args:
        p = Path(args["policy"])
        if "checkpoints" in p.parts:  # a training checkpoint: export it and bench all three
            actor, _ = load_checkpoint(p)
            configs.append((actor.n, actor))
        else:  # an exported file: bench the files themselves (no eager module)
            print(json.dumps({"bench_policy": [bench_files(p, repeats, warmup)]}))
            return
    else:
        specs = [(int(args["n"]), [int(w) for w in args["widths"].split(",")],
                  args.get("encode", "none"))] if "n" in args else \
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
    print(json.dumps({"bench_policy": results}))


if __name__ == "__main__":
    main(sys.argv[1:])
