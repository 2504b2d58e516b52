"""Per-decision cost of every controller and of the students (paper, Fig. "progression" (c)).

One thread throughout (``torch.set_num_threads(1)``, PIQP ``num_threads=1``, ONNX Runtime with
one intra-op thread, sequential).  Per N in ``arms`` (default ``[n2,n3]``):

* **PID** (``DecoupledPID``) and **LQR** (``LQR``, coupled gain): wall and thread-CPU time of
  ``act(x, target)`` for a batch of one, in closed loop with the plant (``hybridrl.plant.step``,
  5 ms) from home toward the random feasible targets of ``scripts/bench_mpc.py``
  (``sample_targets``).  The first call of each run (LQR: the Riccati gain of a new reference)
  is reported separately as ``first_call``.
* **MPC** (``TwoTimescaleMPC``): ``scripts/bench_mpc.py`` itself, imported and run with
  ``arm=nN solves=S`` (one decision = one outer solve, every 20 ms): *cached* is the QP solve
  through PIQP's ``update()`` on a set-up solver, *cached, whole outer step* adds the
  feedforward, deviation coordinates and bounds, *rebuilt* solves the very same problems with
  the sparse matrices assembled and ``qpsolvers.solve_qp`` set up from scratch every call.
* **Students** (``StudentActor``), one observation [1, D]: torch eager (``inference_mode``),
  the torch.export program (``.pt2``) and ONNX Runtime, ``repeats`` calls after ``warmup``.  N = 2: the committed
  export ``models/n2_dagger_student.pt2`` / ``.onnx`` (eager: a ``StudentActor`` of the export's
  config with the ONNX file's weights loaded, checked equal to the .pt2 program); N = 3: a
  fresh ``[1024]*3`` student with the ``(sin, cos)`` encoding (D = 4N + 6 = 18) exported to a
  temporary folder.  ONNX Runtime is timed as ``load_policy`` runs a decision
  (``LoadedPolicy.run_one``: the batch of one through bound, preallocated buffers) and through
  a plain ``InferenceSession.run`` with a feed dict (``student_onnx_session_run``).  Also ONNX
  Runtime's dynamic int8 quantization of the same ONNX file (``student_onnx_int8``; its
  largest action difference from the float model on 64 random observations is recorded: score
  it with the protocol before using it).  A dense MLP's cost does not depend on its weights,
  so the untrained N = 3 network times the same as a trained one of the same shape.
* **The recommended deployment file** per N (``RECOMMENDED``: the fastest variant scored within
  0.5 points of the fp32 export in ``docs/results.md`` section 8), loaded by ``load_policy``
  and timed through ``run_one`` (``student_recommended``).  The student backends and this file
  are timed interleaved, ``rounds`` rounds of ``repeats / rounds`` calls each, so that
  a burst of another process's load does not fall on one backend only.

* **The robust student** per N (``ROBUST``: the student inside the disturbance observer with
  the goal integrator and the safety layer, ``hybridrl.robust_graph``):
  ``bench_policy.bench_robust`` run on it, its ONNX graph's one-arm call (batch fixed at 1,
  bound buffers) - wall time only.

Every row gives the median and the 95th percentile, wall clock and thread CPU time (the latter
robust to preemption on a shared machine); the machine's load average is recorded before and
after.  Reference lines: the 5 ms control step and the MPC's 20 ms outer cadence.

    python scripts/experiments/latency.py overwrite=true        # rewrites docs/latency.json
    python scripts/experiments/latency.py arms=[n2] repeats=2000 mpc_solves=100 out=/tmp/l.json
    python scripts/experiments/latency.py only=controllers out=/tmp/c.json

Prints one JSON object last (the file's content).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import arm_n, creatable, key, parse, refuse_committed
from hybridrl.plant import presets, step
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.policy import StudentActor, actor_from_onnx, export, load_policy
from hybridrl.scripts import load_script
from hybridrl.sysinfo import cpu_info
from hybridrl.teachers.lqr import LQR
from hybridrl.teachers.pid import DecoupledPID
from hybridrl.timing import median_p95

ROOT = Path(__file__).resolve().parents[2]
bench_mpc = load_script("bench_mpc.py")  # sample_targets and the MPC benchmark
bench_policy = load_script("bench_policy.py")  # the students' latency targets

CONTROL_STEP_MS = 5.0
MPC_CADENCE_MS = 20.0
N2_EXPORT = ROOT / "models" / "n2_dagger_student.pt2"
RECOMMENDED = {2: ROOT / "models" / "n2_dagger_student_small_fp32_folded.onnx",
               3: ROOT / "models" / "n3_widened_student_small_int8.onnx"}
ROBUST = {2: ROOT / "models" / "n2_robust_student.onnx",
          3: ROOT / "models" / "n3_widened_robust_student.onnx"}
PAPER = {
    "machine": "one pinned thread of an Intel i7-12700K",
    "student_ms": {"2": 0.18, "3": 0.32},
    "mpc_outer_solve_ms_n2": [34.0, 118.0],
    "pid_lqr_ms": "below 0.1 at every N",
    "text": "the student's forward pass costs 0.18 ms at N = 2 ([256, 256]) and 0.32 ms at "
            "N = 3 ([1024x3], 2.13M parameters); MPC needs 34-118 ms per outer solve at N = 2; "
            "the cached MPC exceeds the 5 ms step at both N and its 20 ms cadence at N = 3; "
            "rebuilding the QP every solve costs 5-15x more",
}


def stats(wall_ns, cpu_ns=None) -> dict:
    """{"n", "median_ms", "p95_ms"[, "cpu_median_ms", "cpu_p95_ms"]} of samples in ns."""
    out = {"samples": int(np.size(wall_ns)), **median_p95(wall_ns, 1e6, "ms")}
    if cpu_ns is not None:
        c = median_p95(cpu_ns, 1e6, "ms")
        out.update(cpu_median_ms=c["median_ms"], cpu_p95_ms=c["p95_ms"])
    return out


def time_calls(fn, x, repeats: int, warmup: int):
    """Wall and thread-CPU ns of ``repeats`` calls fn(x) after ``warmup`` calls: ([R], [R])."""
    for _ in range(warmup):
        fn(x)
    wall, cpu = np.empty(repeats), np.empty(repeats)
    for i in range(repeats):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        fn(x)
        t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
        wall[i], cpu[i] = t1 - t0, c1 - c0
    return wall, cpu


def time_interleaved(calls: dict, repeats: int, warmup: int, rounds: int) -> dict:
    """``calls`` {name: (fn, x)} timed in ``rounds`` interleaved rounds of ``repeats // rounds``
    calls each (``warmup`` calls before the first round, 20 before each later one), so that a
    burst of another process's load hits every entry alike.  -> {name: (wall [R], cpu [R])}."""
    per = max(1, repeats // rounds)
    out = {k: ([], []) for k in calls}
    for i in range(rounds):
        for k, (fn, x) in calls.items():
            w, c = time_calls(fn, x, per, warmup if i == 0 else min(warmup, 20))
            out[k][0].append(w)
            out[k][1].append(c)
    return {k: (np.concatenate(w), np.concatenate(c)) for k, (w, c) in out.items()}


def controller_latency(ctrl, p, targets, steps: int, bar=None, plant: str = "torch") -> dict:
    """Closed-loop per-call cost of ``ctrl.act(x [1, 6N], target [1, 2N])`` over the runs to
    ``targets`` [R, 2N] (``steps`` 5 ms steps each); the first call of each run separately.

    plant: ``"torch"`` steps the loop with ``hybridrl.plant.step`` (thousands of torch ops per
    step between two decisions), ``"scalar"`` with ``plant.scalar.scalar_step`` (one native
    call, as a deployment's controller process would see: little else runs between
    decisions).  Only ``act`` is timed either way."""
    if plant == "scalar":
        from hybridrl.plant.scalar import scalar_step

        sstep = scalar_step(p)
        advance = lambda x, u: sstep(x[0], u[0]).unsqueeze(0)  # noqa: E731
    elif plant == "torch":
        advance = lambda x, u: step(p, x, u)  # noqa: E731
    else:
        raise ValueError(f"plant={plant!r}; allowed: 'torch', 'scalar'")
    q_home = torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64)
    x_home, _ = equilibrium_state(p, q_home)
    wall, cpu, first_w, first_c = [], [], [], []
    for tgt in targets:
        ctrl.reset(1)
        x, tgt = x_home.clone(), tgt.unsqueeze(0)
        for k in range(steps):
            c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
            u = ctrl.act(x, tgt)
            t1, c1 = time.perf_counter_ns(), time.thread_time_ns()
            (first_w if k == 0 else wall).append(t1 - t0)
            (first_c if k == 0 else cpu).append(c1 - c0)
            x = advance(x, u)
            if bar is not None:
                bar.update(1)
    out = stats(wall, cpu)
    out["first_call"] = stats(first_w, first_c)
    out["finite"] = bool(torch.isfinite(x).all())
    return out


def mpc_latency(n: int, solves: int, steps: int, seed: int) -> dict:
    """``scripts/bench_mpc.py arm=nN solves=S`` run in-process; its JSON result."""
    with tempfile.TemporaryDirectory() as tmp:
        with contextlib.redirect_stdout(io.StringIO()):
            bench_mpc.main([f"arm=n{n}", f"solves={solves}", f"episode_steps={steps}",
                            f"seed={seed}", f"out={tmp}"])
        return json.loads((Path(tmp) / f"bench_mpc_n{n}.json").read_text())


def _onnx_session(path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def eager_from_onnx(pt_path: Path) -> StudentActor:
    """A ``StudentActor`` of the export's network config with the ONNX file's weights."""
    return actor_from_onnx(pt_path.with_suffix(".onnx"))[0]


def student_latency(actor: StudentActor, pt: Path, onnx_path: Path, repeats: int, warmup: int,
                    seed: int, rounds: int = 25, recommended: Path | None = None) -> dict:
    """Eager / torch.export program / ONNX Runtime per-call cost on one observation [1, D],
    and the ``recommended`` file's (``run_one``), interleaved in ``rounds`` rounds."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(1, actor.obs_dim, generator=g)
    ts = load_policy(pt).module  # the .pt2 ExportedProgram's module
    lp = load_policy(onnx_path, threads=1)
    sess = _onnx_session(onnx_path)
    xb = torch.randn(64, actor.obs_dim, generator=g)
    with torch.inference_mode():
        a_e, a_t = actor(xb), ts(xb)
    a_o = torch.from_numpy(sess.run(None, {"observation": xb.numpy()})[0])
    agree = {"eager_vs_exported_program": float((a_e - a_t).abs().max()),
             "eager_vs_onnx": float((a_e - a_o).abs().max())}

    def eager(o):
        with torch.inference_mode():
            return actor(o)

    def script(o):
        with torch.inference_mode():
            return ts(o)

    import logging

    from onnxruntime.quantization import QuantType, quantize_dynamic

    with tempfile.TemporaryDirectory() as tmp:  # ONNX Runtime's dynamic int8 weights
        q8 = Path(tmp) / "int8.onnx"
        level = logging.getLogger().level
        logging.getLogger().setLevel(logging.ERROR)
        try:
            quantize_dynamic(str(onnx_path), str(q8), weight_type=QuantType.QInt8)
        finally:
            logging.getLogger().setLevel(level)
        sq = _onnx_session(q8)
    agree["onnx_int8_vs_onnx"] = float(np.abs(sq.run(None, {"observation": xb.numpy()})[0]
                                              - a_o.numpy()).max())
    xn = x.numpy()
    out = {}
    agree["run_one_vs_onnx"] = float(np.abs(lp.run_one(xn) - sess.run(None, {
        "observation": xn})[0]).max())
    calls = {"eager": (eager, x), "exported_program": (script, x), "onnx": (lp.run_one, xn),
             "onnx_session_run": (lambda o: sess.run(None, {"observation": o})[0], xn),
             "onnx_int8": (lambda o: sq.run(None, {"observation": o})[0], xn)}
    if recommended is not None:
        rec = load_policy(recommended, threads=1)
        calls["recommended"] = (rec.run_one, torch.randn(1, actor.obs_dim, generator=g).numpy())
        net = rec.metadata["network"]
        out["recommended_file"] = {"file": str(recommended.relative_to(ROOT)),
                                   "widths": net["widths"],
                                   "variant": (rec.metadata.get("quantization")
                                               or rec.metadata.get("variant") or {}).get(
                                       "variant")}
    for name, (w, c) in time_interleaved(calls, repeats, warmup, rounds).items():
        out[name] = stats(w, c)
    out["rounds"] = rounds
    out["max_action_diff"] = agree
    out["params"] = int(sum(p.numel() for p in actor.parameters()))
    return out


def _arms(v) -> str | None:
    bad = [x for x in v if x not in ("n2", "n3")]
    return f"{bad[0]!r}; allowed: n2, n3" if bad else None


@dataclass
class Keys:
    arms: list[str] = key(length=(1, None), check=_arms, default=["n2", "n3"],
                          allowed="a non-empty list of n2, n3")
    repeats: int = key(ge=1, default=5000)  # timed calls per student backend
    warmup: int = key(ge=0, default=300)
    rounds: int = key(ge=1, default=25)  # interleaved rounds over the student backends
    ctrl_runs: int = key(ge=1, default=8)  # closed-loop runs for PID and LQR
    ctrl_steps: int = key(ge=1, default=200)  # 5 ms steps per run
    mpc_solves: int = key(ge=1, default=300)  # outer solves per N (bench_mpc)
    seed: int = key(ge=0, default=0)
    # controllers: PID and LQR only, in closed loop with both plant paths (torch step and the
    # scalar step), interleaved per run
    only: str = key(choices=("all", "controllers"), default="all")
    out: str = key(check=creatable, default=str(ROOT / "docs" / "latency.json"))
    overwrite: bool = key(default=False)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("latency.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=[arm_n(x) for x in cfg["arms"]], argv=argv)
    if a.only == "controllers":
        return controllers_only(a)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    import onnxruntime
    import piqp

    res = {
        "command": "python scripts/experiments/latency.py " + " ".join(argv),
        "machine": {"processor": platform.processor() or platform.machine(),
                    "cpus": os.cpu_count(), "python": platform.python_version(),
                    "torch": torch.__version__, "onnxruntime": onnxruntime.__version__,
                    "piqp": getattr(piqp, "__version__", "?"),
                    "note": "shared machine, 2 cores used by several engineers at once; "
                            "medians are robust, p95 and wall times include preemption"},
        "threads": 1, "load_avg_start": list(load0),
        "control_step_ms": CONTROL_STEP_MS, "mpc_cadence_ms": MPC_CADENCE_MS,
        "student_targets_us": {str(k): v for k, v in bench_policy.TARGET_US.items()},
        "weights_note": "N = 2 students are the committed export; the N = 3 student is a fresh, "
                        "untrained [1024]*3 StudentActor: a dense MLP's latency does not depend "
                        "on its weights",
        "paper": PAPER, "rows": [], "detail": {},
    }
    gen = torch.Generator().manual_seed(a.seed)
    for n in a.n:
        p = presets(n)
        det = res["detail"][str(n)] = {}
        targets = bench_mpc.sample_targets(p, a.ctrl_runs, gen)
        with tqdm(total=2 * a.ctrl_runs * a.ctrl_steps, desc=f"PID, LQR N={n}", unit="step",
                  file=sys.stderr) as bar:
            det["pid"] = controller_latency(DecoupledPID(p), p, targets, a.ctrl_steps, bar)
            det["lqr"] = controller_latency(LQR(p), p, targets, a.ctrl_steps, bar)
        mpc = mpc_latency(n, a.mpc_solves, 200, a.seed)
        c, r = mpc["cached"], mpc["rebuilt"]
        det["mpc"] = {k: mpc[k] for k in ("horizon", "episodes", "solves_total", "failures",
                                          "colliding_steps", "speedup_median",
                                          "cached_rebuilt_max_rel_diff_du0", "load_avg_1min")}
        det["mpc"].update(cached=c, rebuilt=r)
        if n == 2:
            actor, pt, ox, origin = eager_from_onnx(N2_EXPORT), N2_EXPORT, \
                N2_EXPORT.with_suffix(".onnx"), str(N2_EXPORT.relative_to(ROOT))
            tmp = None
        else:
            tmp = tempfile.TemporaryDirectory()
            actor = StudentActor(4 * n + 6, n, [1024] * 3, "sincos").eval()
            paths = export(actor, Path(tmp.name) / "n3_student", {"N": n})
            pt, ox, origin = Path(paths["pt2"]), Path(paths["onnx"]), \
                "fresh StudentActor(18, 3, [1024]*3, 'sincos'), exported to a temp dir"
        rec = RECOMMENDED.get(n)
        st = student_latency(actor, pt, ox, a.repeats, a.warmup, a.seed, a.rounds,
                             rec if rec is not None and rec.exists() else None)
        if tmp is not None:
            tmp.cleanup()
        det["student"] = {"source": origin, "widths": actor.widths, "encode": actor.encode,
                          "obs_dim": actor.obs_dim, **st}

        def row(key, label, s, what, cpu=True):
            r_ = {"n": n, "key": key, "label": label, "median_ms": s["median_ms"],
                  "p95_ms": s["p95_ms"], "samples": s.get("samples", s.get("n")), "what": what}
            if cpu and "cpu_median_ms" in s:
                r_.update(cpu_median_ms=s["cpu_median_ms"], cpu_p95_ms=s["cpu_p95_ms"])
            res["rows"].append(r_)

        row("pid", "PID", det["pid"], "DecoupledPID.act, batch 1, per 5 ms step")
        row("lqr", "LQR", det["lqr"], "LQR.act (cached gain), batch 1, per 5 ms step")
        row("mpc_cached", "MPC cached", {**c, "cpu_median_ms": c["cpu"]["median_ms"],
                                         "cpu_p95_ms": c["cpu"]["p95_ms"]},
            "outer QP solve, PIQP update() on a set-up solver (bench_mpc 'cached')")
        row("mpc_cached_outer", "MPC cached, whole outer step", c["outer_step"],
            "feedforward, deviation coordinates, bounds and the cached QP (bench_mpc "
            "'outer_step')", cpu=False)
        row("mpc_rebuilt", "MPC rebuilt", {**r, "cpu_median_ms": r["cpu"]["median_ms"],
                                           "cpu_p95_ms": r["cpu"]["p95_ms"]},
            "the same outer QPs, assembled and set up through qpsolvers every call "
            "(bench_mpc 'rebuilt')")
        for k, lab in (("eager", "student, torch eager"), ("exported_program", "student, torch.export (.pt2)"),
                       ("onnx", "student, ONNX Runtime"),
                       ("onnx_session_run", "student, ONNX Runtime, session.run"),
                       ("onnx_int8", "student, ONNX Runtime, int8")):
            row(f"student_{k}", lab, st[k], f"{actor.widths} forward pass, one observation [1, "
                f"{actor.obs_dim}]")
        rob = ROBUST.get(n)
        if rob is not None and rob.exists():  # the robust student (issue 21): its own bench
            rb = bench_policy.bench_robust(rob, min(a.repeats, 3000), a.warmup,
                                           rounds=min(a.rounds, 10))
            det["robust"] = rb
            e = rb["entries"][f"{rob.name} (one arm: batch 1, bound)"]
            row("robust_onnx", "robust student, ONNX Runtime",
                {"median_ms": e["median_us"] / 1e3, "p95_ms": e["p95_us"] / 1e3,
                 "n": e["calls"]},
                f"{rob.name}: observer + goal integrator + safety layer + student in one ONNX "
                "graph, one observation and carry (LoadedPolicy.run_one_stateful)", cpu=False)
        if "recommended" in st:
            f = st["recommended_file"]
            row("student_recommended", "student, recommended, ONNX Runtime",
                st["recommended"], f"{Path(f['file']).name} ({f['widths']}), "
                "load_policy(...).run_one, one observation, interleaved with the rows above")
    best = {str(n): min(r_["median_ms"] for r_ in res["rows"]  # float models (int8 aside)
                        if r_["n"] == n and r_["key"] in ("student_eager", "student_exported_program",
                                                          "student_onnx"))
            for n in a.n}
    res["student_best_float_median_ms"] = best
    res["student_meets_target"] = {k: v * 1e3 <= bench_policy.TARGET_US[int(k)]
                                   for k, v in best.items()}
    res["student_recommended_meets_target"] = {
        str(r_["n"]): r_["median_ms"] * 1e3 <= bench_policy.TARGET_US[int(r_["n"])]
        for r_ in res["rows"] if r_["key"] == "student_recommended"}
    res["student_best_float_cpu_median_ms"] = {
        str(n): min(r_["cpu_median_ms"] for r_ in res["rows"]
                    if r_["n"] == n and r_["key"] in ("student_eager", "student_exported_program",
                                                      "student_onnx")) for n in a.n}
    return _finish(res, a.out, t_start)


def _finish(res: dict, out, t_start: float) -> dict:
    """Stamp the end load, the CPU (``cpu_info``) and wall time, write ``res`` to ``out`` and
    print it as JSON."""
    res["load_avg_end"] = list(os.getloadavg())
    res["cpu"] = cpu_info()
    res["wall_seconds"] = time.perf_counter() - t_start
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(json.dumps(res))
    return res


def controllers_only(a) -> dict:
    """``only=controllers``: PID and LQR decisions at batch 1, the loop stepped by the torch
    plant and by the scalar plant, alternating per closed-loop run (so that a change of load
    hits both alike); one JSON to ``out``."""
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    res = {"command": "python scripts/experiments/latency.py " + " ".join(a.argv),
           "threads": 1, "load_avg_start": list(os.getloadavg()), "target_ms": 0.05,
           "detail": {}}
    gen = torch.Generator().manual_seed(a.seed)
    for n in a.n:
        p = presets(n)
        targets = bench_mpc.sample_targets(p, a.ctrl_runs, gen)
        det = res["detail"][str(n)] = {}
        for name, make in (("pid", DecoupledPID), ("lqr", LQR)):
            samples = {"torch": [], "scalar": []}
            for i in range(a.ctrl_runs):
                order = ("torch", "scalar") if i % 2 == 0 else ("scalar", "torch")
                for plant in order:
                    samples[plant].append(controller_latency(make(p), p, targets[i:i + 1],
                                                             a.ctrl_steps, plant=plant))
            for plant, runs in samples.items():
                det[f"{name}_{plant}_plant"] = {
                    "median_ms": float(np.median([r_["median_ms"] for r_ in runs])),
                    "p95_ms": float(np.median([r_["p95_ms"] for r_ in runs])),
                    "cpu_median_ms": float(np.median([r_["cpu_median_ms"] for r_ in runs])),
                    "runs": len(runs), "steps_per_run": a.ctrl_steps,
                    "finite": all(r_["finite"] for r_ in runs)}
    return _finish(res, a.out, t_start)


if __name__ == "__main__":
    run_main(main)
