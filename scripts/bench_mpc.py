"""Outer-solve time of the two-timescale MPC: cached (PIQP update) vs rebuilt (qpsolvers) QP.

Closed-loop runs of one N-segment arm (5 ms steps) from home toward random feasible targets under
``TwoTimescaleMPC`` (PIQP, ``sparse_multistage`` KKT, update() + solve), one thread.  The plant is
stepped by ``plant.scalar.scalar_step`` (``plant=scalar``, the default: the compiled batch-1
step a single-arm loop runs) or by ``hybridrl.plant.step`` at batch 1 (``plant=torch``, the
loop of the results before issue 13 item 3); the two agree to round-off.  The plant step is not
timed; what runs between two solves (the plant, the controller's inner-loop calls) decides how
cold the solver's caches are, so the choice moves the timings: the output names the plant path
(``plant``) and the controller path (``controller_path``: one float64 CPU arm without
estimator or observer takes ``TwoTimescaleMPC``'s numpy/float batch-1 path).  Every outer QP met in those runs is recorded and then solved again, from the same
data, through the rebuilt path (sparse matrices assembled and ``qpsolvers.solve_qp`` set up from
scratch every call, same solver and KKT backend), so both columns time the same problems.

Reported per path: median and 95th percentile wall time of the QP solve (``StageQP.solve``:
writing b and the bounds, the solver's update/setup, its solve, unpacking), the same as thread
CPU time (robust to preemption on a shared machine), PIQP's own update/solve timers, the Python
overhead (wall minus PIQP's timers), interior-point iterations, and for the cached path the
controller's whole outer step (feedforward, deviation coordinates, bounds, QP).  Solves that
linearize or set up a new solver (the first of each reference) are reported separately, not in
the hot-path columns.

    python scripts/bench_mpc.py arm=n3 solves=600
    python scripts/bench_mpc.py arm=n3 solves=600 plant=torch  # the torch plant between solves
    python scripts/bench_mpc.py arm=n4 soft=off affine=false   # the controller before issue 3's follow-up
    python scripts/bench_mpc.py arm=n3 "solver_settings={eps_abs: 1e-6}"   # over the defaults
    python scripts/bench_mpc.py arm=n3 "solver_settings={eps_duality_gap_abs: null}"  # PIQP's

``solver_settings`` is merged over the controller's PIQP settings
(``teachers.mpc.DEFAULT_SOLVER_SETTINGS``); a ``null`` value drops that setting (PIQP's own
default); the JSON records the effective settings.  YAML needs the space after each colon.

Also reported: failed solves, colliding steps (all, and between adjacent bellows), relaxed solves
(a soft state box's slack active) and the largest predicted violation (rad, m).  The controller
runs with its defaults (soft boxes in fallback mode, axial affine correction, no preview) unless
``soft`` / ``affine=false`` say otherwise.

Prints one JSON object last and writes ``bench_mpc_n{N}.md`` and ``.json`` into ``out`` (a committed file there only with ``overwrite=true``).
"""

from __future__ import annotations

import json
import math
import os
import platform
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, creatable, key, parse, refuse_committed
from hybridrl.plant import collision_report, step
from hybridrl.plant.kinematics import collision_potential, touching_angle
from hybridrl.plant.linearize import equilibrium_state, holding_inputs
from hybridrl.plant.params import presets
from hybridrl.plant.scalar import scalar_step
from hybridrl.sysinfo import cpu_info
from hybridrl.teachers.mpc import DEFAULT_SOLVER_SETTINGS, TwoTimescaleMPC
from hybridrl.timing import median_p95


def sample_targets(p, n_targets: int, gen: torch.Generator, margin: float = 0.25):
    """Random feasible joint targets [n_targets, 2N]: yaw in [-1, 1] rad, pitch within the
    collision limit less ``margin``, lengths 3 mm inside the box, holding pressure in
    [1 kPa, 0.8 P_max], holding torque within 0.8 tau_max, and clear of every collision (the
    smooth collision potential with a 0.15 margin is zero, so non-adjacent bellows, which the
    MPC does not constrain, are not in contact at the target either); rejection sampling."""
    out = []
    while len(out) < n_targets:
        th = (torch.rand(64, p.n, generator=gen, dtype=torch.float64) * 2 - 1)
        for i in range(p.n):
            t = touching_angle(p, i)
            if not math.isinf(t):
                th[:, i] *= t - margin
        L = p.L_min + 0.003 + torch.rand(64, p.n, generator=gen, dtype=torch.float64) * (
            p.L_max - p.L_min - 0.006)
        q = torch.stack([th, L], -1).flatten(-2)
        tau0, P0 = holding_inputs(p, q)
        ok = ((P0 > 1e3) & (P0 < 0.8 * p.P_max)).all(-1) & (tau0.abs() < 0.8 * p.tau_max).all(-1)
        ok &= collision_potential(p, q, margin=0.15) == 0
        out += list(q[ok])
    return torch.stack(out[:n_targets])


PLANTS = ("scalar", "torch")


def make_advance(p, plant: str):
    """The closed loop's plant step, ``advance(x [1, 6N], u [1, 2N]) -> x' [1, 6N]`` (torch,
    float64): ``"scalar"`` through ``plant.scalar.scalar_step`` (numba, one native call),
    ``"torch"`` through ``hybridrl.plant.step``."""
    if plant == "torch":
        return lambda x, u: step(p, x, u)
    if plant != "scalar":
        raise ValueError(f"plant={plant!r}; allowed: {PLANTS}")
    sstep = scalar_step(p)
    return lambda x, u: torch.from_numpy(sstep(x.numpy()[0], u.numpy()[0])[None])


def _stats(v):
    v = np.asarray(v, dtype=float) * 1e3
    v = v[np.isfinite(v)]
    if v.size == 0:
        return dict(n=0)
    return dict(n=int(v.size), **median_p95(v, 1.0, "ms"), mean_ms=float(v.mean()),
                max_ms=float(v.max()))


def _settings_error(v) -> str | None:
    """Why ``solver_settings`` is not a mapping of PIQP settings to numbers/booleans/null (None:
    it is); ``{eps_abs:1e-6}`` without the space is YAML for the key 'eps_abs:1e-6'."""
    import piqp

    known = {k for k in dir(piqp.SparseSolver().settings) if not k.startswith("_")}
    known -= {"kkt_solver", "num_threads", "verbose", "compute_timings"}  # the bench sets them
    if not isinstance(v, dict):
        return "not a mapping"
    for k, x in v.items():
        if isinstance(k, str) and ":" in k and k.split(":")[0] in known:
            return (f"{k!r} is read as one key: YAML needs a space after the colon "
                    f"({{{k.split(':')[0]}: {k.split(':', 1)[1]}}})")
        if k not in known:
            return f"unknown PIQP setting {k!r} (known: {', '.join(sorted(known))})"
        if x is not None and not isinstance(x, (int, float)):
            return f"{k}={x!r} is not a number or boolean"
    return None


def _references_error(v) -> str | None:
    if not isinstance(v, list):
        return "not a list"
    for i, x in enumerate(v):
        err = _settings_error(x)
        if err:
            return f"item {i}: {err}"
    return None


@dataclass
class Keys:
    arm: str = arm("n3", ARMS_ANY)
    solves: int = key(ge=1, default=600)  # minimum number of outer solves
    episode_steps: int = key(ge=1, default=200)  # 5 ms steps per closed-loop run
    horizon: int = key(ge=1, default=25)
    seed: int = key(ge=0, default=0)
    out: str = key(check=creatable, allowed="a folder for the table and the JSON",
                   default="outputs/bench_mpc")
    # PIQP settings for both paths over the controller's, e.g. {eps_abs: 1e-6}; null drops one
    solver_settings: dict = key(default={}, check=_settings_error,
                                allowed="a mapping of PIQP setting names to numbers or booleans "
                                        "(null: PIQP's default), e.g. {eps_abs: 1e-6}")
    # soft state boxes: the exact-penalty QP only when the hard one fails, always, or never
    soft: str = key(choices=("fallback", "always", "off"), default="fallback")
    affine: bool = key(default=True)  # false: no affine linearization-error term
    # between controller calls: 'scalar' plant.scalar.scalar_step (one compiled call per 5 ms
    # step, a single-arm loop); 'torch' hybridrl.plant.step at batch 1 (before issue 13 item 3)
    plant: str = key(choices=PLANTS, default="scalar")
    # the back-to-back replay is also run, interleaved, under each of these settings over the
    # above (same-run references; the default: PIQP's own absolute duality-gap tolerance, the
    # controller's before issue 22)
    references: list[dict] = key(default=[{"eps_duality_gap_abs": None}], check=_references_error,
                           allowed="a list of PIQP settings mappings over solver_settings, e.g. "
                                   "[{eps_duality_gap_abs: null}, {tau: 0.99}]")
    overwrite: bool = key(default=False)


def effective_settings(over: dict, base: dict | None = None) -> dict:
    """``base`` (default: the controller's PIQP settings) with ``over`` merged in (a None value
    drops a setting)."""
    out = dict(DEFAULT_SOLVER_SETTINGS if base is None else base)
    for k, v in over.items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = v
    return out


def _check(a: dict) -> None:
    stem = Path(a["out"]) / f"bench_mpc_{a['arm']}"
    refuse_committed(a, "out", stem.with_suffix(".json"), stem.with_suffix(".md"))


def main(argv=None):
    cfg = parse("bench_mpc.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]), no_affine=not cfg["affine"])
    settings = effective_settings(a.solver_settings)
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    p = presets(a.n)
    gen = torch.Generator().manual_seed(a.seed)
    per_ep = math.ceil(a.episode_steps / 4)
    n_ep = max(1, math.ceil(a.solves / per_ep))
    targets = sample_targets(p, n_ep, gen)
    q_home = torch.tensor([[0.0, p.L_rest] * p.n], dtype=torch.float64)
    x_home, _ = equilibrium_state(p, q_home)
    mpc = TwoTimescaleMPC(p, horizon=a.horizon, num_threads=1, soft_state=a.soft,
                          affine_correction=not a.no_affine,
                          solver_settings=settings)
    record = []
    colliding = failures = relaxed = colliding_adj = 0
    viol = dict(theta_rad=0.0, L_m=0.0)
    final_err = []
    advance = make_advance(p, a.plant)
    with tqdm(total=n_ep * a.episode_steps, desc=f"closed loop N={a.n}", unit="step") as bar:
        for e in range(n_ep):
            mpc.reset(1)
            mpc.record = record
            tgt = targets[e:e + 1]
            x = x_home.clone()
            xs = []
            for _ in range(a.episode_steps):
                x = advance(x, mpc.act(x, tgt))
                xs.append(x)
            bar.update(a.episode_steps)
            # collisions of every step of the run, in one batched call after it (per step, these
            # torch calls ran between the controller's solves)
            qs = torch.cat(xs).unflatten(-1, (p.n, 6))[..., [0, 2]].flatten(-2)
            adj, non = collision_report(p, qs)
            colliding += int((adj | non).sum())
            colliding_adj += int(adj.sum())
            q = qs[-1:]
            failures += mpc.n_failures
            relaxed += mpc.n_slack_active
            viol = {k: max(v, mpc.max_violation[k]) for k, v in viol.items()}
            final_err.append(float((q - tgt).abs()[0, 0::2].max()))
    # hot path: solves that reuse a set-up solver
    hot = [r for r in record if not r["sol"].extra["setup"]]
    cold = [r for r in record if r["sol"].extra["setup"]]
    sols = [r["sol"] for r in hot]
    cached = _stats([s.t_total for s in sols])
    cached["cpu"] = _stats([s.t_cpu for s in sols])
    cached["piqp_update"] = _stats([s.t_update for s in sols])
    cached["piqp_solve"] = _stats([s.t_solve for s in sols])
    cached["python_overhead"] = _stats([s.t_total - s.t_update - s.t_solve for s in sols])
    cached["iterations_median"] = float(np.median([s.iterations for s in sols])) if sols else None
    cached["first_solve_with_setup"] = _stats([r["sol"].t_total for r in cold])
    outer = [t for r, t in zip(record, mpc_outer_times(record)) if not r["sol"].extra["setup"]]
    cached["outer_step"] = _stats(outer)
    # rebuilt path on the very same problems
    reb_t, reb_cpu, agree = [], [], 0.0
    rebuilt_qps = {}
    for r in tqdm(hot, desc="rebuilt (qpsolvers)", unit="solve"):
        qp = r["qp"]
        if id(qp) not in rebuilt_qps:
            rebuilt_qps[id(qp)] = qp.like(backend="qpsolvers", qp_solver="piqp", num_threads=1,
                                          solver_settings=settings)
        s = rebuilt_qps[id(qp)].solve(r["dx0"], r["u_lo"], r["u_hi"], r["x_lo"], r["x_hi"],
                                      r["x_ref"], r["d_aff"])
        reb_t.append(s.t_total)
        reb_cpu.append(s.t_cpu)
        if s.ok and r["sol"].ok:
            scale = np.abs(r["sol"].du[0]) + 1e-3 * np.abs(r["sol"].du).max(0) + 1e-9
            agree = max(agree, float((np.abs(s.du[0] - r["sol"].du[0]) / scale).max()))
    rebuilt = _stats(reb_t)
    rebuilt["cpu"] = _stats(reb_cpu)
    res = dict(
        n=a.n, horizon=a.horizon, episodes=n_ep, episode_steps=a.episode_steps,
        solves_total=len(record), colliding_steps=colliding, failures=failures,
        colliding_steps_adjacent=colliding_adj, slack_active=relaxed, max_violation=viol,
        soft_state=mpc.soft_mode, affine_correction=mpc.affine_correction,
        reference_preview=mpc.reference_preview,
        final_max_joint_err_rad_median=float(np.median(final_err)),
        cached=cached, rebuilt=rebuilt,
        speedup_median=(rebuilt.get("median_ms", math.nan) / cached["median_ms"]) if cached.get("n") else None,
        cached_rebuilt_max_rel_diff_du0=agree,
        target=dict(median_ms=1.0, p95_ms=2.0),
        met_wall=bool(cached.get("n") and cached["median_ms"] < 1.0 and cached["p95_ms"] < 2.0),
        met_cpu=bool(cached.get("n") and cached["cpu"]["median_ms"] < 1.0 and cached["cpu"]["p95_ms"] < 2.0),
        load_avg_1min=os.getloadavg()[0], cpus=os.cpu_count(), machine=platform.processor() or platform.machine(),
        cpu=cpu_info(),
        kkt_solver="sparse_multistage", threads=1, solver_settings=settings, plant=a.plant,
        controller_path="numpy/float batch-1 path" if mpc._float_step(x, tgt) else "torch path",
    )
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    ref_settings = [effective_settings(r, base=settings) for r in a.references]
    replays = replay_warm(record, [settings] + ref_settings)
    res["replay_warm"] = replays[0]["stats"]
    res["references"] = [reference_block(replays[0], rep, st)
                         for rep, st in zip(replays[1:], ref_settings)]
    (out / f"bench_mpc_n{a.n}.json").write_text(json.dumps(res, indent=1))
    (out / f"bench_mpc_n{a.n}.md").write_text(markdown(res))
    print(json.dumps(res))


def replay_warm(record, settings_list, reps: int = 3):
    """The same hot-path problems solved back to back (caches warm, best of ``reps`` per
    problem, thread CPU time): what the solver needs without the plant simulation in between.

    One replay per entry of ``settings_list``, interleaved problem by problem (each settings on
    its own set-up solvers), so that the comparison is of the same run and the same moment of a
    shared machine.  -> one dict per settings: the timing stats, the iterations (median, mean)
    and du0 [n_hot, n_u] (SI, the first input of every solve; NaN where it failed)."""
    hot = [r for r in record if not r["sol"].extra["setup"]]
    qps = [{} for _ in settings_list]
    best = [np.full(len(hot), np.inf) for _ in settings_list]
    its = [np.zeros(len(hot)) for _ in settings_list]
    du0 = [None for _ in settings_list]
    for rep in range(reps):
        for i, r in enumerate(hot):
            qp = r["qp"]
            args = (r["dx0"], r["u_lo"], r["u_hi"], r["x_lo"], r["x_hi"], r["x_ref"], r["d_aff"])
            for j, settings in enumerate(settings_list):
                if id(qp) not in qps[j]:
                    qps[j][id(qp)] = qp.like(backend="piqp", num_threads=1,
                                             solver_settings=settings)
                    qps[j][id(qp)].solve(*args)
                sol = qps[j][id(qp)].solve(*args)
                best[j][i] = min(best[j][i], sol.t_cpu)
                if rep == 0:
                    if du0[j] is None:
                        du0[j] = np.full((len(hot), sol.du.shape[1]), np.nan)
                    its[j][i] = sol.iterations
                    if sol.ok:
                        du0[j][i] = sol.du[0]
    return [dict(stats=_stats(b), iterations_median=float(np.median(it)) if len(it) else None,
                 iterations_mean=float(it.mean()) if len(it) else None,
                 iterations_max=int(it.max()) if len(it) else None, du0=d)
            for b, it, d in zip(best, its, du0)]


def reference_block(cur, ref, ref_settings) -> dict:
    """A reference replay against the current one (``replay_warm`` entries): its settings,
    timings, iterations, the ratio of the medians (reference / current), its failed solves and
    the largest first-input differences."""
    d = np.abs(ref["du0"] - cur["du0"]) if cur["du0"] is not None else np.zeros((0, 2))
    d = d[np.isfinite(d).all(1)]
    return dict(settings=ref_settings, replay_warm=ref["stats"],
                iterations_median=ref["iterations_median"],
                iterations_mean=ref["iterations_mean"],
                iterations_mean_current=cur["iterations_mean"],
                iterations_max=ref["iterations_max"],
                failures=int(np.isnan(ref["du0"]).any(1).sum()) if ref["du0"] is not None else 0,
                ratio_median=(ref["stats"]["median_ms"] / cur["stats"]["median_ms"]
                              if cur["stats"].get("n") else None),
                max_abs_du0_diff=dict(torque_Nm=float(d[:, 0::2].max()) if d.size else None,
                                      pressure_Pa=float(d[:, 1::2].max()) if d.size else None))


def mpc_outer_times(record):
    """Outer-step wall time per record entry (stored by the controller in the same order)."""
    return [r.get("outer", math.nan) for r in record]


def markdown(r):
    c, b = r["cached"], r["rebuilt"]
    f = lambda d, k="median_ms": f"{d.get(k, float('nan')):.3f}"
    lines = [
        f"Outer-solve time, N = {r['n']}, H = {r['horizon']}, one thread, {c['n']} hot-path solves "
        f"from {r['episodes']} closed-loop runs (load average {r['load_avg_1min']:.1f} on "
        f"{r['cpus']} cores, {(r.get('cpu') or {}).get('model')}); plant stepped by the {r['plant']} path "
        f"({'plant.scalar.scalar_step' if r['plant'] == 'scalar' else 'hybridrl.plant.step, batch 1'}), "
        f"controller on its {r['controller_path']}.",
        "",
        "| path | median wall (ms) | p95 wall (ms) | median CPU (ms) | p95 CPU (ms) |",
        "|---|---|---|---|---|",
        f"| cached (PIQP update + multistage KKT) | {f(c)} | {f(c, 'p95_ms')} | {f(c['cpu'])} | {f(c['cpu'], 'p95_ms')} |",
        f"| rebuilt (qpsolvers, setup every call) | {f(b)} | {f(b, 'p95_ms')} | {f(b['cpu'])} | {f(b['cpu'], 'p95_ms')} |",
        "",
        "| cached-path part | median (ms) | p95 (ms) |",
        "|---|---|---|",
        f"| PIQP update() | {f(c['piqp_update'])} | {f(c['piqp_update'], 'p95_ms')} |",
        f"| PIQP solve() | {f(c['piqp_solve'])} | {f(c['piqp_solve'], 'p95_ms')} |",
        f"| Python around the solver | {f(c['python_overhead'])} | {f(c['python_overhead'], 'p95_ms')} |",
        f"| whole outer step (feedforward, bounds, QP) | {f(c['outer_step'])} | {f(c['outer_step'], 'p95_ms')} |",
        f"| first solve of a reference (linearize excluded, setup included) | {f(c['first_solve_with_setup'])} | {f(c['first_solve_with_setup'], 'p95_ms')} |",
        f"| same problems replayed back to back (warm caches, CPU, best of 3) | {f(r['replay_warm'])} | {f(r['replay_warm'], 'p95_ms')} |",
        *[f"| the same replay, interleaved, under {ref['settings']} | {f(ref['replay_warm'])} | {f(ref['replay_warm'], 'p95_ms')} |"
          for ref in r["references"]],
        "",
        f"Median interior-point iterations {c['iterations_median']}; colliding steps "
        f"{r['colliding_steps']}; failed solves {r['failures']}; relaxed solves (a slack active) "
        f"{r['slack_active']}, largest predicted violation {r['max_violation']['theta_rad']:.2e} rad "
        f"/ {r['max_violation']['L_m'] * 1e3:.3f} mm; cached vs rebuilt max relative "
        f"difference of the first input {r['cached_rebuilt_max_rel_diff_du0']:.1e}; PIQP settings "
        f"changed from PIQP's defaults: {r['solver_settings'] or 'none'} (plus "
        f"kkt_solver=sparse_multistage, num_threads=1).",
        *[f"Reference replay {i + 1}: {ref['ratio_median']:.2f}x the current median, "
          f"{ref['iterations_mean']:.2f} mean iterations against "
          f"{ref['iterations_mean_current']:.2f}, {ref['failures']} failed; first inputs within "
          f"{ref['max_abs_du0_diff']['torque_Nm']:.1e} N m and "
          f"{ref['max_abs_du0_diff']['pressure_Pa']:.1e} Pa of the current settings'."
          for i, ref in enumerate(r["references"])],
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    run_main(main)
