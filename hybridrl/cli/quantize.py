"""Quantize an exported student and score every variant in closed loop beside the float file.

    python scripts/quantize.py policy=models/n3_widened_student.onnx
    python scripts/quantize.py policy=models/n2_dagger_student.onnx variants=[int8_dynamic] \\
        episodes=100 seeds=[1000] out=/tmp/q.json

Keys (``key=value``):
  policy        the float ONNX export (``hybridrl.policy.export``)
  variants      a list of ``int8_dynamic``, ``int8_static`` (``hybridrl.quantize.VARIANTS``)
                and their ``_inner`` forms (only the hidden-to-hidden layers quantized, the
                first and last linear layers kept in float), and ``fp32_folded`` (the same
                fp32 network with its input normalization folded into the first layer and
                the head cut to the action mean); default: the four int8 ones
  calib_goals   goals of the calibration rollouts (default 256): the float policy is rolled out
                from home and the observations it meets calibrate the static variants' ranges
  calib_seed    their goal seed (default 70000: disjoint from the evaluation seeds 1000 / 2000
                and from the training and held-out goal seeds)
  calib_method  minmax | percentile (default minmax)
  calib_obs     observations used for calibration (default 4096, drawn uniformly)
  episodes      goals per evaluation seed (default 500)
  seeds         evaluation seeds (default [1000,2000])
  max_drop      points of pooled settled success a variant may lose and still be recommended
                (default 0.5)
  out_dir       where the variants go (default: beside the policy, ``<stem>_<variant>.onnx``)
  out           optional JSON report path
  repeats       single-decision timings per file (one thread, default 3000)
  overwrite     true: replace existing variant files / report (default false: refused, so
                a committed model is not overwritten by accident)

Every variant and the float file are evaluated on the same goals (same seeds), timed on one
thread on observations from the calibration rollouts (median and p95 of ``LoadedPolicy.run_one``,
the bound batch-of-one call a decision makes), and compared on their
actions there (max and RMS difference).  The recommended variant is the fastest one whose pooled
settled success is within ``max_drop`` points of the float file's and whose collisions do not
rise; none is recommended otherwise.  Prints a table and, last, one JSON object.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import creatable, key, parse, seeds
from hybridrl.config import ConfigError, refuse_bad_input
from hybridrl.timing import median_p95

PROG = "quantize.py"
ALL_VARIANTS = ("int8_dynamic", "int8_dynamic_inner", "int8_static", "int8_static_inner",
                "fp32_folded")


def _calib_methods():
    from hybridrl.quantize import CALIB_METHODS

    return CALIB_METHODS


def _float_onnx(v) -> str | None:
    if v is None:
        return None
    return None if Path(v).is_file() and str(v).endswith(".onnx") else "not an .onnx file"


@dataclass
class QuantizeKeys:
    policy: Optional[str] = key(check=_float_onnx, null="required: the float .onnx export",
                                default=None)
    variants: list[str] = key(choices=ALL_VARIANTS, length=(1, None),
                              default=list(ALL_VARIANTS[:4]))
    calib_goals: int = key(ge=1, default=256)
    calib_seed: int = key(ge=0, default=70000)
    calib_method: str = key(choices=_calib_methods, default="minmax")
    calib_obs: int = key(ge=1, default=4096)
    episodes: int = key(ge=1, default=500)
    seeds: list[int] = seeds()
    max_drop: float = key(ge=0, default=0.5)
    out_dir: Optional[str] = key(null="beside the policy", default=None)
    out: Optional[str] = key(check=creatable, null="no report file", default=None)
    repeats: int = key(ge=1, default=3000)
    overwrite: bool = key(default=False)


def _check(cfg: dict) -> None:
    if cfg["policy"] is None:
        raise ConfigError("policy: missing; give policy=FILE.onnx (a float export)")
    # the files it writes (each variant beside the policy or in out_dir, the report): an
    # existing one (a committed model) only with overwrite=true
    p = Path(cfg["policy"])
    out_dir = Path(cfg["out_dir"] or p.parent)
    there = [str(f) for f in [out_dir / f"{p.stem}_{v}.onnx" for v in cfg["variants"]]
             + ([Path(cfg["out"])] if cfg["out"] else []) if f.exists()]
    if there and not cfg["overwrite"]:
        raise ConfigError(f"would overwrite {', '.join(there)}; give overwrite=true to replace "
                          "them, or out_dir= / out= elsewhere")


class _Recorder:
    """Protocol policy wrapping a loaded file; keeps every observation it was asked to act on."""

    def __init__(self, fn, action_mode):
        self.fn, self.action_mode, self.obs = fn, action_mode, []

    def reset(self, td):
        pass

    @torch.no_grad()
    def act(self, td):
        o = td.get("observation")
        self.obs.append(o.float().clone())
        return self.fn(o)


def _timing(lp, obs: np.ndarray, repeats: int) -> dict:
    x = obs[:1]
    for _ in range(min(300, repeats)):
        lp.run_one(x)
    ts = np.empty(repeats)
    for i in range(repeats):
        x = obs[i % len(obs)][None]
        t0 = time.perf_counter_ns()
        lp.run_one(x)
        ts[i] = time.perf_counter_ns() - t0
    return median_p95(ts, 1e3, "us")


def main(argv=None):
    """Bad input (a key, a value, the policy file) raises ``BadInput`` before any work."""
    cfg = parse(PROG, QuantizeKeys, argv, __doc__, _check)
    if cfg is None:  # --help
        return None
    torch.set_num_threads(1)
    from hybridrl.envs.goals import GOAL_SAMPLERS
    from hybridrl.eval.metrics import rate
    from hybridrl.eval.protocol import PolicyAdapter, evaluate
    from hybridrl.plant import presets
    from hybridrl.policy import load_policy
    from hybridrl.quantize import quantize
    from hybridrl.sysinfo import cpu_info

    src = Path(cfg["policy"])
    with refuse_bad_input(PROG):
        try:
            flt = load_policy(src, threads=1)
        except Exception as e:  # noqa: BLE001 - any unreadable file is the user's input
            raise ConfigError(f"policy={src}: not a readable ONNX export "
                              f"({type(e).__name__}: {e})") from None
        meta = flt.metadata
        if "network" not in meta:
            raise ConfigError(f"policy={src}: no hybridrl metadata (not written by "
                              "hybridrl.policy.export)")
        if meta.get("quantization"):
            raise ConfigError(f"policy={src} is already a quantized variant; give the float "
                              "export")
    n = int(meta.get("N", meta["network"]["n"]))
    task = meta.get("task") or "raw"
    p = presets(n)
    sampler = GOAL_SAMPLERS[task](p)
    env_kwargs = dict(meta.get("obs_options", {}))
    out_dir = Path(cfg["out_dir"] or src.parent)
    t_start = time.perf_counter()

    # 1. calibration observations: the float policy's own closed-loop states
    rec = _Recorder(flt, flt.action_mode)
    with tqdm(total=cfg["calib_goals"] * 500, desc="calibration rollouts", unit="step",
              mininterval=2.0, file=sys.stderr) as bar:
        evaluate(rec, p, episodes=cfg["calib_goals"], seed=cfg["calib_seed"],
                 goal_sampler=sampler, env_kwargs=env_kwargs, progress=bar.update)
    all_obs = torch.cat(rec.obs).numpy()
    g = np.random.default_rng(cfg["calib_seed"])
    pick = g.choice(len(all_obs), size=min(cfg["calib_obs"], len(all_obs)), replace=False)
    calib = np.ascontiguousarray(all_obs[np.sort(pick)], dtype=np.float32)

    # 2. the variants
    files = {"float": src}
    records = {}
    for v in cfg["variants"]:
        dst = out_dir / f"{src.stem}_{v}.onnx"
        base = v.removesuffix("_inner")
        records[v] = quantize(src, dst, base, calib_obs=calib if base == "int8_static" else None,
                              calib_method=cfg["calib_method"],
                              keep_fp32=("first", "last") if v.endswith("_inner") else ())
        if base == "int8_static":
            records[v]["calibration"] = (f"{len(calib)} observations of the float policy's "
                                         f"rollouts on {cfg['calib_goals']} goals of seed "
                                         f"{cfg['calib_seed']}")
        files[v] = dst

    # 3. actions, timing and closed-loop success of every file on the same goals
    ref = flt(calib).numpy()
    rows = {}
    for name, f in files.items():
        lp = flt if name == "float" else load_policy(f, threads=1)
        a = lp(calib).numpy()
        row = {"file": str(f), "bytes": f.stat().st_size,
               "action_diff_max": float(np.abs(a - ref).max()),
               "action_diff_rms": float(np.sqrt(np.mean((a - ref) ** 2))),
               "timing_one_thread": _timing(lp, calib, cfg["repeats"]), "seeds": {}}
        k = c = tot = 0
        for s in cfg["seeds"]:
            with tqdm(total=cfg["episodes"] * 500, desc=f"{name} seed {s}", unit="step",
                      mininterval=2.0, file=sys.stderr) as bar:
                r = evaluate(PolicyAdapter(lp, lp.action_mode), p, episodes=cfg["episodes"],
                             seed=s, goal_sampler=sampler, env_kwargs=env_kwargs,
                             progress=bar.update)
            row["seeds"][str(s)] = {"success": r.success, "collision": r.collision,
                                    "mean_steps_to_settle": r.mean_steps_to_settle}
            k += r.success["k"]
            c += r.collision["k"]
            tot += r.success["n"]
        row["pooled_success"], row["pooled_collision"] = rate(k, tot), rate(c, tot)
        rows[name] = row

    base_s = rows["float"]["pooled_success"]["rate"]
    base_c = rows["float"]["pooled_collision"]["k"]
    ok = []
    for name, row in rows.items():
        row["success_drop_points"] = 100 * (base_s - row["pooled_success"]["rate"])
        if name != "float":
            row["quantization"] = records[name]
            row["recommended_ok"] = (row["success_drop_points"] <= cfg["max_drop"]
                                     and row["pooled_collision"]["k"] <= base_c)
            if row["recommended_ok"]:
                ok.append(name)
    rec_name = min(ok, key=lambda v: rows[v]["timing_one_thread"]["median_us"]) if ok else None
    print(f"{'file':<26}{'settled':>9}{'95% CI':>17}{'coll.':>7}{'drop':>7}{'median us':>11}"
          f"{'p95 us':>9}{'max |da|':>10}", file=sys.stderr)
    for name, row in rows.items():
        s, t = row["pooled_success"], row["timing_one_thread"]
        print(f"{name:<26}{100 * s['rate']:>8.1f}%  [{100 * s['low']:5.1f}, {100 * s['high']:5.1f}]"
              f"{row['pooled_collision']['k']:>7}{row['success_drop_points']:>7.1f}"
              f"{t['median_us']:>11.1f}{t['p95_us']:>9.1f}{row['action_diff_max']:>10.4f}",
              file=sys.stderr)
    print(f"recommended: {rec_name or 'none (every variant loses more than max_drop points)'}",
          file=sys.stderr)
    out = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.items()},
           "n": n, "task": task, "rows": rows, "recommended": rec_name, "cpu": cpu_info(),
           "wall_seconds": time.perf_counter() - t_start,
           "command": "python scripts/quantize.py " + " ".join(sys.argv[1:] if argv is None
                                                               else argv)}
    if cfg["out"]:
        Path(cfg["out"]).write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(json.dumps(out, default=float))
    return out


def entry() -> None:
    """``hybridrl-quantize`` (``python scripts/quantize.py``): bad input in one line, exit 2."""
    run_main(main)
