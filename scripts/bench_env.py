"""Benchmark: env steps per second of the full coupled plant (and of the TorchRL env).

One env step = ``hybridrl.plant.step`` over dt = 5 ms with the validated substeps
(``p.substeps``, ``p.rigid_every``), batched.  Measured at batch 1, 64, 1024 and ``--batch``
(float32 by default), from a spread of states around the home posture under the holding
inputs plus noise, best of ``--repeats`` timed blocks.  If ``hybridrl.envs`` is importable,
the TorchRL env's ``step`` (action map, inner pressure loop, plant, reward, termination) is
timed on the same batches as a second set of keys.

    python scripts/bench_env.py --n 3 --batch 4096        # prints one JSON line
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from tqdm import tqdm

from hybridrl.plant import presets, step
from hybridrl.plant.linearize import equilibrium_state


def _states(p, B, dtype, g):
    q = torch.zeros(B, p.nq, dtype=torch.float64)
    q[:, 0::2] = 0.3 * torch.randn(B, p.n, generator=g, dtype=torch.float64)
    q[:, 1::2] = 0.060 + 0.01 * torch.rand(B, p.n, generator=g, dtype=torch.float64)
    x, u = equilibrium_state(p, q)
    x = x.clone()
    x[:, 1::6] += 0.2 * torch.randn(B, p.n, generator=g, dtype=torch.float64)
    x[:, 4::6] = x[:, 4::6].clamp(0.0, p.P_max)
    u = u + torch.randn(B, p.nq, generator=g, dtype=torch.float64) * torch.tensor(
        [0.05, 2e-4] * p.n, dtype=torch.float64)
    return x.to(dtype), u.to(dtype)


def _best_rate(fn, B, steps, repeats):
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(steps):
            fn()
        best = min(best, (time.perf_counter() - t) / steps)
    return B / best


def bench_plant(p, B, dtype, repeats, g):
    x0, u = _states(p, B, dtype, g)
    state = {"x": x0}

    def fn():
        state["x"] = step(p, state["x"], u)

    steps = max(3, min(200, 20000 // B))
    return _best_rate(fn, B, steps, repeats)


def bench_env(p, B, dtype, repeats):
    from hybridrl.envs import make_env

    env = make_env("goal", params=p, batch_size=B, seed=0, dtype=dtype)
    td = env.reset()
    a = env.home_action()
    holder = {"td": td}

    def fn():
        td = holder["td"]
        td.set("action", a)
        holder["td"] = env.step_and_maybe_reset(td)[1]

    steps = max(3, min(200, 20000 // B))
    return _best_rate(fn, B, steps, repeats)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-env", action="store_true", help="time the plant only")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    p = presets(args.n)
    g = torch.Generator().manual_seed(0)
    batches = sorted({1, 64, 1024, args.batch})
    out = {"n": p.n, "threads": torch.get_num_threads(), "dtype": args.dtype, "dt_s": p.dt,
           "substeps": p.substeps, "rigid_every": p.rigid_every}
    try:
        import hybridrl.envs  # noqa: F401
        have_env = not args.no_env
    except ImportError:
        have_env = False
    jobs = [("plant", B) for B in batches] + ([("env", B) for B in batches] if have_env else [])
    for kind, B in tqdm(jobs, desc="bench"):
        if kind == "plant":
            out[f"steps_per_s_b{B}"] = round(bench_plant(p, B, dtype, args.repeats, g), 1)
        else:
            out[f"env_steps_per_s_b{B}"] = round(bench_env(p, B, dtype, args.repeats), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
