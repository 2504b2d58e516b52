"""RQ5: MPC outer-solve cost against segment count N = 1..4, cached vs rebuilt QP.

Runs ``scripts/bench_mpc.py arm=nN`` (closed-loop runs toward random feasible targets, one
thread; cached = PIQP update() + multistage KKT, rebuilt = qpsolvers with setup every call on the
same problems) for each N in its own process, and tabulates median / p95 wall and CPU time per
outer solve next to the paper's CVXPY figures (cached 34-118 ms at N = 2, above the 20 ms cadence
at N = 3, growing 4.4x from N = 2 to 3; rebuilt 5-15x the cached cost).

    python scripts/experiments/rq5_mpc_cost.py                    # N = 1..4, 520 solves each
    python scripts/experiments/rq5_mpc_cost.py quick=true         # N = 1, 2, a few solves (tests)
    python scripts/experiments/rq5_mpc_cost.py arms=[n2,n3] solves=200

Prints one JSON object last and writes ``rq5_mpc_cost.md`` / ``.json`` into ``out``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm_n, creatable, key, parse, refuse_committed

BENCH = Path(__file__).resolve().parents[1] / "bench_mpc.py"
PAPER = {2: "34-118 (cached, CVXPY)", 3: "> 20 (misses cadence)"}


def _arms(v) -> str | None:
    bad = [x for x in v if x not in ARMS_ANY]
    return f"{bad[0]!r}; allowed: {', '.join(ARMS_ANY)}" if bad else None


@dataclass
class Keys:
    arms: list[str] = key(length=(1, None), check=_arms, default=["n1", "n2", "n3", "n4"],
                          allowed=f"a non-empty list of {', '.join(ARMS_ANY)}")
    solves: int = key(ge=1, default=520)  # outer solves per N (at least)
    episode_steps: int = key(ge=1, default=200)
    seed: int = key(ge=0, default=0)
    quick: bool = key(default=False)  # N = 1, 2 with a tiny budget (smoke test)
    out: str = key(check=creatable, default="outputs/rq5_mpc_cost")
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    refuse_committed(a, "out", *(Path(a["out"]) / f"rq5_mpc_cost{s}" for s in (".md", ".json")))


def main(argv=None):
    cfg = parse("rq5_mpc_cost.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, ns=[arm_n(x) for x in cfg["arms"]])
    if a.quick:
        a.ns, a.solves, a.episode_steps = [1, 2], 8, 16
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in tqdm(a.ns, desc="N", unit="N"):
        cmd = [sys.executable, str(BENCH), f"arm=n{n}", f"solves={a.solves}",
               f"episode_steps={a.episode_steps}", f"seed={a.seed}", f"out={out / f'n{n}'}"]
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise RuntimeError(f"bench_mpc.py arm=n{n} failed:\n{r.stderr[-3000:]}")
        b = json.loads(r.stdout.strip().splitlines()[-1])
        c, rb = b["cached"], b["rebuilt"]
        rows.append(dict(
            n=n, solves=c["n"], failures=b["failures"], colliding_steps=b["colliding_steps"],
            cached_median_ms=c["median_ms"], cached_p95_ms=c["p95_ms"],
            cached_cpu_median_ms=c["cpu"]["median_ms"], cached_cpu_p95_ms=c["cpu"]["p95_ms"],
            rebuilt_median_ms=rb["median_ms"], rebuilt_p95_ms=rb["p95_ms"],
            rebuilt_cpu_median_ms=rb["cpu"]["median_ms"],
            iterations_median=c["iterations_median"], outer_step_median_ms=c["outer_step"]["median_ms"],
            speedup_median=b["speedup_median"], load_avg_1min=b["load_avg_1min"]))
    lines = ["| N | solves | cached median / p95 wall (ms) | cached median / p95 CPU (ms) | "
             "rebuilt median / p95 wall (ms) | rebuilt / cached | IP iterations | paper (ms) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['n']} | {r['solves']} | {r['cached_median_ms']:.3f} / {r['cached_p95_ms']:.3f} | "
            f"{r['cached_cpu_median_ms']:.3f} / {r['cached_cpu_p95_ms']:.3f} | "
            f"{r['rebuilt_median_ms']:.3f} / {r['rebuilt_p95_ms']:.3f} | {r['speedup_median']:.1f}x | "
            f"{r['iterations_median']:.0f} | {PAPER.get(r['n'], '-')} |")
    growth = {}
    by_n = {r["n"]: r for r in rows}
    for n in by_n:
        if n + 1 in by_n:
            growth[f"{n}->{n + 1}"] = by_n[n + 1]["cached_cpu_median_ms"] / by_n[n]["cached_cpu_median_ms"]
    res = dict(rows=rows, cached_cpu_growth=growth, paper_growth_2_to_3_cached=4.4,
               paper_growth_2_to_3_rebuilt=1.5)
    (out / "rq5_mpc_cost.md").write_text("\n".join(lines) + "\n")
    (out / "rq5_mpc_cost.json").write_text(json.dumps(res, indent=1))
    print(json.dumps(res))


if __name__ == "__main__":
    run_main(main)
