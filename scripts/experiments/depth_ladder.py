"""The depth ladder (paper, Table "Three-segment arm": [1024] x 2..5 on one aggregate).

Refits a DAgger run's final aggregate (``RUN/data/aggregate``) with the run's own fit config
and student encoding, changing only the number of hidden layers of ``width`` units, and scores
each refit with the protocol on the run's task at the evaluation seeds:

    python scripts/experiments/depth_ladder.py run_dir=RUN depths=[2,3,4,5] epochs=20 \\
        episodes=500 seeds=[1000,2000] out=outputs/depth_ladder_n3.json

Every refit is a fresh network with the same training seed; the fit state of each depth is kept
under ``work_dir`` (default ``RUN/ladder``), so an interrupted ladder resumes per epoch.
Prints a markdown table and, last, one JSON object.
"""

from __future__ import annotations

import copy
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

import torch
from omegaconf import OmegaConf

from hybridrl.algos.common import eval_student, fit_student, selection_fn
from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, key, parse, refuse_committed, seeds, train_run
from hybridrl.data import schema as S
from hybridrl.eval.protocol import pooled
from hybridrl.pipeline import build_context
from hybridrl.policy import save_checkpoint
from hybridrl.seeds import derive

ROOT = Path(__file__).resolve().parents[2]

# paper, Table "Three-segment arm" (widened task, pooled over seeds 1000 / 2000)
PAPER_N3 = {2: "within the seed spread", 3: "94.2 % (final)", 4: "within the seed spread",
            5: "seed-sensitive"}


@dataclass
class Keys:
    run_dir: Optional[str] = key(check=train_run, allowed="a scripts/train.py algo=dagger run",
                                 default=None)
    depths: list[int] = key(length=(1, None), ge=1, default=[2, 3, 4, 5])
    width: int = key(ge=1, default=1024)
    epochs: Optional[int] = key(ge=1, null="the run's fit.epochs", default=None)
    episodes: int = key(ge=1, default=500)  # evaluation episodes per seed
    seeds: list[int] = seeds()
    work_dir: Optional[str] = key(check=creatable, null="RUN/ladder", default=None)
    out: Optional[str] = key(check=creatable, null="no file", default=None)
    threads: int = key(ge=1, default=1)
    overwrite: bool = key(default=False)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("depth_ladder.py", Keys, argv, __doc__, lambda c: refuse_committed(c, "out"))
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg)
    torch.set_num_threads(a.threads)
    run = Path(a.run_dir)
    base = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))
    base["labeller"]["backend"] = "serial"  # only canonicalization is needed here
    base["resume"] = True  # per-epoch resume of every refit
    if a.epochs is not None:
        base["fit"]["epochs"] = int(a.epochs)
    work = Path(a.work_dir) if a.work_dir else run / "ladder"
    work.mkdir(parents=True, exist_ok=True)
    data = S.load_dataset(run / "data" / "aggregate")
    rows, out = [], {"run_dir": str(run), "aggregate": int(data.batch_size[0]),
                     "width": a.width, "epochs": base["fit"]["epochs"], "seeds": a.seeds,
                     "episodes": a.episodes, "encode": base["student"].get("encode"),
                     "training_seed": base["seed"], "depths": {}}
    for depth in a.depths:
        cfg = copy.deepcopy(base)
        cfg["student"]["widths"] = [a.width] * depth
        ctx = build_context(cfg, work)
        t0 = time.perf_counter()
        # the run's selection rule, closed-loop selection included (on DAgger's held-out seed)
        sel = (selection_fn(ctx, cfg, derive("selection", cfg["seed"]))
               if cfg["fit"]["select"] == "success" else None)
        actor, info = fit_student(ctx, cfg, data, f"depth{depth}", int(cfg["seed"]), sel)
        t_fit = time.perf_counter() - t0
        save_checkpoint(actor, work / f"depth{depth}.pt", {"info": info})
        res = [eval_student(ctx, actor, a.episodes, s) for s in a.seeds]
        ctx.writer.close()
        pl = pooled_summaries(res)
        out["depths"][str(depth)] = {"fit": info, "fit_seconds": t_fit, "per_seed": res,
                                     "pooled": pl,
                                     "parameters": sum(p.numel() for p in actor.parameters())}
        per_seed = " / ".join(f"{100 * r['success']['rate']:.1f}" for r in res)
        rows.append(f"| [{a.width}] x {depth} | {per_seed} % | {100 * pl['success']['rate']:.1f} % "
                    f"[{100 * pl['success']['low']:.1f}, {100 * pl['success']['high']:.1f}] | "
                    f"{100 * pl['collision']['rate']:.1f} % | {info['val_mse']:.4f} | "
                    f"{PAPER_N3.get(depth, '')} |")
        print(rows[-1], file=sys.stderr, flush=True)
    table = "\n".join(["| hidden layers | success per seed | pooled (95 % CI) | coll. | val MSE "
                       "| paper |", "|---|---|---|---|---|---|", *rows])
    out["table_md"] = table
    out["command"] = "python scripts/experiments/depth_ladder.py " + " ".join(argv)
    print(table, file=sys.stderr)
    if a.out:
        Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    print(json.dumps(out, default=float))
    return out


def pooled_summaries(summaries):
    """Pool protocol summaries (dicts with success/collision {k, n}) over seeds."""
    class _R:
        def __init__(self, d):
            self.success, self.collision, self.divergence = (d["success"], d["collision"],
                                                             d["divergence"])
    return pooled([_R(d) for d in summaries])


if __name__ == "__main__":
    run_main(main)
