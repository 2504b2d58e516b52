"""Benchmark: env steps per second of the full coupled plant (and of the TorchRL env), beside
MuJoCo on the same chain's rigid part.

One env step = ``hybridrl.plant.step`` over dt = 5 ms with the validated substeps
(``p.substeps``, ``p.rigid_every``), batched.  Measured at batch 1, 64, 1024 and ``batch``
(float32 by default), from a spread of states around the home posture under the holding
inputs plus noise, best of ``repeats`` timed blocks.  If ``hybridrl.envs`` is importable,
the TorchRL env's ``step`` (action map, inner pressure loop, plant, reward, termination) is
timed on the same batches as a second set of keys.

Reference (with the optional ``bench`` extra, ``pip install -e '.[bench]'``): at ``batch``
the plant is timed in blocks interleaved with blocks of ``mujoco.rollout`` (one ``MjData`` per
thread, ``threads`` threads) on a MuJoCo model of the rigid chain only (``mujoco_mjcf``: the
bodies of ``kinematics.bodies(p)``, slide joints for the bellows, hinges for the revolute
joints, gravity on, no contacts, no joint limits, no damping, Euler integrator, 1 ms timestep,
5 substeps per 5 ms env step; a motor on every joint holds the same inputs as the plant's
gravity-holding torques/forces, so the chain stays near its start).  Both get the same number
of env steps per block from the same initial q, q'; MuJoCo runs float64.  Keys: best-of-blocks
``plant_steps_per_s`` and ``mujoco_rigid_steps_per_s``, their ``ratio_plant_over_mujoco``, the
medians, for each the process CPU time per env step (``time.process_time``, all threads: median
block, in us) and CPU/wall over its blocks, and ``ratio_plant_over_mujoco_cpu``, the ratio of
env steps per CPU second.  ``load_avg_start``/``load_avg_end``: ``os.getloadavg()``.
At ``batch`` the plant's ``steps_per_s_b<batch>`` is this comparison's ``plant_steps_per_s``.
Without MuJoCo those keys are absent and ``"mujoco": "not installed"`` says so.

    python scripts/bench_env.py arm=n3 batch=4096          # prints one JSON line
    python scripts/bench_env.py arm=n3 batch=4096 threads=1 env=false   # the plant only
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, key, parse
from hybridrl.plant import bodies, gravity, presets, split_state, step
from hybridrl.plant.integrate import compiled_step
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.sysinfo import cpu_info

MUJOCO_DT = 1e-3  # s, MuJoCo timestep (the reference's substep)
MUJOCO_MIN = (3, 2, 7)  # mujoco.rollout takes one MjData per thread from 3.2.7 on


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


def _block(fn, steps):
    """Run ``fn`` ``steps`` times: (wall s, process CPU s of all threads)."""
    t, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        fn()
    return time.perf_counter() - t, time.process_time() - c


def _best_rate(fn, B, steps, repeats):
    fn()  # warm-up
    return B * steps / min(_block(fn, steps)[0] for _ in range(repeats))


def _steps_per_block(B):
    # at least ~1e5 env steps per timed block (24 steps at B = 4096, ~0.1-0.3 s): blocks of
    # 20k env steps (4 steps at B = 4096, ~60 ms) measured each engine's per-block start-up
    # (its worker threads waking, the other engine's caches) as much as its stepping, and
    # moved the same code between 1.9x and 2.5x MuJoCo from run to run on a Zen 3 EPYC
    return max(3, min(200, 100_000 // B))


def _plant_fn(p, x0, u, compiled=False):
    state = {"x": x0}
    fstep = compiled_step(p) if compiled else (lambda x, u: step(p, x, u))

    def fn():
        state["x"] = fstep(state["x"], u)
    return fn


def bench_plant(p, B, dtype, repeats, g, compiled=False):
    x0, u = _states(p, B, dtype, g)
    return _best_rate(_plant_fn(p, x0, u, compiled), B, _steps_per_block(B), repeats)


def bench_scalar(p, repeats, g, steps=400):
    """Batch 1 through ``plant.scalar.scalar_step`` (numba, float64): env steps/s."""
    from hybridrl.plant.scalar import scalar_step

    x0, u = _states(p, 1, torch.float64, g)
    fstep = scalar_step(p)
    state = {"x": x0[0].numpy().copy()}
    ua = u[0].numpy().copy()

    def fn():
        state["x"] = fstep(state["x"], ua)
    return _best_rate(fn, 1, steps, repeats)


def bench_env(p, B, dtype, repeats, compiled=False):
    from hybridrl.envs import make_env

    env = make_env("goal", params=p, batch_size=B, seed=0, dtype=dtype, compile_plant=compiled)
    td = env.reset()
    a = env.home_action()
    holder = {"td": td}

    def fn():
        td = holder["td"]
        td.set("action", a)
        holder["td"] = env.step_and_maybe_reset(td)[1]

    return _best_rate(fn, B, _steps_per_block(B), repeats)


# ---------------------------------------------------------------------------------------------
# MuJoCo reference: the rigid chain only
# ---------------------------------------------------------------------------------------------
def load_mujoco():
    """(mujoco module, None), or (None, why not) if it is missing or older than 3.2.7."""
    try:
        import mujoco
        from mujoco import rollout  # noqa: F401
    except ImportError:
        return None, "not installed"
    version = tuple(int(v) for v in mujoco.__version__.split(".")[:3] if v.isdigit())
    if version < MUJOCO_MIN:
        return None, f"mujoco {mujoco.__version__} too old (rollout with one MjData per thread " \
                     f"needs >= {'.'.join(map(str, MUJOCO_MIN))})"
    return mujoco, None


def _num(v) -> str:
    return repr(float(v))


def mujoco_mjcf(p) -> str:
    """MJCF of the rigid chain of ``p``: the bodies, frames and joints of ``urdf.urdf_string``.

    World = the URDF's ``base`` (z up, gravity -g z).  Segment i: body ``housing_i`` at the
    previous top plate with hinge ``theta_i`` (axis z for yaw, y for pitch), body ``plate_i`` at
    (0, 0, l_i) in it with slide ``L_i`` along z (qpos = L_i, as q), each with the mass, centre
    of mass and full inertia tensor of ``kinematics.bodies(p)``; site ``ee`` at ``ee_offset``.
    Options: timestep 1 ms, Euler (MuJoCo's semi-implicit Euler: q' += h q'', q += h q'; there is
    no damping for it to treat implicitly), contacts off, joints unlimited, no damping or
    armature.  One motor per joint (gear 1, unlimited), in q order: ctrl = [tau_1, F_1, ...].
    """
    bs = bodies(p)
    lines = [f'<mujoco model="hybrid_arm_n{p.n}_rigid">',
             '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
             f'  <option timestep="{_num(MUJOCO_DT)}" integrator="Euler" '
             f'gravity="0 0 {_num(-p.g)}">',
             '    <flag contact="disable"/>',
             '  </option>',
             '  <worldbody>']
    depth = 2
    for i in range(p.n):
        for b, pos, joint in ((bs[2 * i], (0.0, 0.0, 0.0),
                               (f"theta_{i + 1}", "hinge", "0 1 0" if p.is_pitch(i) else "0 0 1")),
                              (bs[2 * i + 1], (0.0, 0.0, p.link_lengths[i]),
                               (f"L_{i + 1}", "slide", "0 0 1"))):
            I = b.inertia
            pad = "  " * depth
            lines += [f'{pad}<body name="{b.name}" pos="{" ".join(map(_num, pos))}">',
                      f'{pad}  <joint name="{joint[0]}" type="{joint[1]}" axis="{joint[2]}"/>',
                      f'{pad}  <inertial pos="{" ".join(map(_num, b.com))}" mass="{_num(b.mass)}" '
                      f'fullinertia="{" ".join(_num(I[k]) for k in (0, 4, 8, 1, 2, 5))}"/>']
            depth += 1
    lines.append(f'{"  " * depth}<site name="ee" pos="{" ".join(map(_num, p.ee_offset))}"/>')
    for depth in range(depth - 1, 1, -1):
        lines.append(f'{"  " * depth}</body>')
    lines += ['  </worldbody>', '  <actuator>']
    lines += [f'    <motor name="u_{j}" joint="{j}" gear="1"/>'
              for i in range(p.n) for j in (f"theta_{i + 1}", f"L_{i + 1}")]
    lines += ['  </actuator>', '</mujoco>', '']
    return "\n".join(lines)


def mujoco_inputs(mujoco, m, p, x, u):
    """MuJoCo initial states [B, nstate] (mjSTATE_FULLPHYSICS, q and q' of the plant states x)
    and motor inputs [B, nu]: the plant's joint torques u_tau, and on each bellows the gravity
    force G_L(q) that the plant's pressure holds at equilibrium."""
    q, qd, _, _ = split_state(p, x.double())
    ctrl = gravity(p, q).clone()
    ctrl[:, 0::2] = u.double()[:, 0::2]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    d = mujoco.MjData(m)
    state = np.empty((x.shape[0], mujoco.mj_stateSize(m, spec)))
    for b, (qb, qdb) in enumerate(zip(q.numpy(), qd.numpy())):
        d.qpos[:], d.qvel[:] = qb, qdb
        mujoco.mj_getState(m, d, state[b], spec)
    return state, np.ascontiguousarray(ctrl.numpy())


def _mujoco_fn(mujoco, p, x0, u, threads):
    """One env step of MuJoCo per call: ``rollout`` of dt / 1 ms substeps on ``threads``
    threads (one MjData each), continuing from the last state of the previous call.
    -> (fn, substeps, model, state [B, nstate], updated in place by fn)."""
    from mujoco import rollout

    m = mujoco.MjModel.from_xml_string(mujoco_mjcf(p))
    k = round(p.dt / MUJOCO_DT)
    datas = [mujoco.MjData(m) for _ in range(threads)]
    init, ctrl = mujoco_inputs(mujoco, m, p, x0, u)
    ctrl = np.ascontiguousarray(np.repeat(ctrl[:, None], k, axis=1))
    out = np.empty((init.shape[0], k, init.shape[1]))
    rollout.rollout(m, datas, init, ctrl, state=out, persistent_pool=True)  # checked once
    models = [m] * init.shape[0]  # skip_checks takes the model per rollout and nstep as given

    def fn():
        rollout.rollout(models, datas, init, ctrl, nstep=k, state=out, skip_checks=True,
                        persistent_pool=True)
        np.copyto(init, out[:, -1])
    return fn, k, m, init


def _summary(blocks, B, steps):
    """Best-of and median rate, median CPU us per env step, CPU/wall over all blocks."""
    walls = [w for w, _ in blocks]
    return dict(steps_per_s=B * steps / min(walls),
                steps_per_s_median=B * steps / statistics.median(walls),
                cpu_us_per_step=1e6 * statistics.median(c for _, c in blocks) / (B * steps),
                cpu_per_wall=sum(c for _, c in blocks) / sum(walls))


def compare(p, B, dtype, repeats, g, threads, mujoco=None, plants=("compiled", "eager")):
    """Plant (compiled: keys ``plant_*``; eager: ``plant_eager_*``) and (if ``mujoco``)
    MuJoCo-rigid blocks interleaved, the order alternating per repeat: dict of the keys."""
    steps = _steps_per_block(B)
    x0, u = _states(p, B, dtype, g)
    fns = {}
    if "compiled" in plants:
        fns["plant"] = _plant_fn(p, x0, u, compiled=True)
    if "eager" in plants:
        fns["plant_eager"] = _plant_fn(p, x0, u)
    out = {}
    if mujoco is not None:
        fns["mujoco_rigid"], k, _, _ = _mujoco_fn(mujoco, p, x0, u, threads)
        out.update(mujoco_version=mujoco.__version__, mujoco_threads=threads,
                   mujoco_timestep_s=MUJOCO_DT, mujoco_substeps=k, mujoco_integrator="Euler")
    for fn in fns.values():
        fn()  # warm-up
    blocks = {name: [] for name in fns}
    names = list(fns)
    for r in range(repeats):
        for name in names if r % 2 == 0 else names[::-1]:
            blocks[name].append(_block(fns[name], steps))
    for name, bl in blocks.items():
        for stat, v in _summary(bl, B, steps).items():
            out[f"{name}_{stat}"] = round(v, 3 if "per_wall" in stat else 1)
    if mujoco is not None:
        from mujoco import rollout
        rollout.shutdown_persistent_pool()
        for name in ("plant", "plant_eager"):
            if name not in fns:
                continue
            tag = name.replace("plant", "", 1)  # "" or "_eager"
            out[f"ratio_plant{tag}_over_mujoco"] = round(
                out[f"{name}_steps_per_s"] / out["mujoco_rigid_steps_per_s"], 3)
            out[f"ratio_plant{tag}_over_mujoco_median"] = round(
                out[f"{name}_steps_per_s_median"] / out["mujoco_rigid_steps_per_s_median"], 3)
            # per CPU second (all threads): steadier than wall clock on a shared machine
            out[f"ratio_plant{tag}_over_mujoco_cpu"] = round(
                out["mujoco_rigid_cpu_us_per_step"] / out[f"{name}_cpu_us_per_step"], 3)
    if "plant" in fns and "plant_eager" in fns:
        out["ratio_compiled_over_eager"] = round(
            out["plant_steps_per_s"] / out["plant_eager_steps_per_s"], 3)
    return out


@dataclass
class Keys:
    arm: str = arm("n3", ARMS_ANY)
    batch: int = key(ge=1, default=4096)
    threads: int = key(ge=1, default=2)
    dtype: str = key(choices=("float32", "float64"), default="float32")
    repeats: int = key(ge=1, default=15)  # best-of: the machine is shared
    env: bool = key(default=True)  # false: time the plant only
    # which plant step to time (compiled: plant.integrate.compiled_step, the first call per
    # batch size compiles, outside the timed blocks)
    plant: str = key(choices=("both", "compiled", "eager"), default="both")
    batches: list[int] = key(ge=1, default=[1, 64, 1024])  # extra batch sizes, no reference


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("bench_env.py", Keys, argv, __doc__)
    if cfg is None:
        return None
    args = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    extra = set(args.batches)
    plants = ("compiled", "eager") if args.plant == "both" else (args.plant,)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    p = presets(args.n)
    g = torch.Generator().manual_seed(0)
    batches = sorted(extra | {args.batch})
    out = {"command": "python scripts/bench_env.py " + " ".join(argv),
           "n": p.n, "threads": torch.get_num_threads(), "dtype": args.dtype, "dt_s": p.dt,
           "substeps": p.substeps, "rigid_every": p.rigid_every, "batch": args.batch,
           "cpus": os.cpu_count(), "cpu": cpu_info(),
           "block_steps": _steps_per_block(args.batch), "passes": "one per plant step",
           "load_avg_start": [round(v, 2) for v in os.getloadavg()]}
    try:
        import hybridrl.envs  # noqa: F401
        have_env = args.env
    except ImportError:
        have_env = False
    mujoco, why_not = load_mujoco()
    if why_not:
        out["mujoco"] = why_not
    jobs = ([("compare", args.batch, None)]
            + [("plant", B, c) for B in batches if B != args.batch for c in plants]
            + ([("env", B, c) for B in batches for c in plants] if have_env else []))
    jobs.append(("scalar", 1, None))
    for kind, B, c in tqdm(jobs, desc="bench"):
        tag = "" if c == "compiled" else "_eager"
        if kind == "compare":
            # each plant step against MuJoCo in a pass of its own: interleaved with the eager
            # step's blocks, the compiled step kept ~1.5 of 2 cores busy instead of 2 (two
            # OpenMP runtimes, torch's and the one inductor's C++ links, handing the cores
            # over), which is not how either runs in use; MuJoCo's figures are the first pass's
            for i, c2 in enumerate(plants):
                r = compare(p, B, dtype, args.repeats, g, args.threads, mujoco, (c2,))
                out.update(r if i == 0 else {k: v for k, v in r.items() if "eager" in k})
                if i > 0 and "mujoco_rigid_steps_per_s" in r:
                    out[f"mujoco_rigid_steps_per_s_{c2}_pass"] = r["mujoco_rigid_steps_per_s"]
            if len(plants) == 2:
                out["ratio_compiled_over_eager"] = round(
                    out["plant_steps_per_s"] / out["plant_eager_steps_per_s"], 3)
            for c2 in plants:
                t2 = "" if c2 == "compiled" else "_eager"
                out[f"steps_per_s{t2}_b{B}"] = out[f"plant{t2}_steps_per_s"]
        elif kind == "scalar":
            out["steps_per_s_scalar_b1"] = round(bench_scalar(p, args.repeats, g), 1)
        elif kind == "plant":
            out[f"steps_per_s{tag}_b{B}"] = round(
                bench_plant(p, B, dtype, args.repeats, g, c == "compiled"), 1)
        else:
            out[f"env_steps_per_s{tag}_b{B}"] = round(
                bench_env(p, B, dtype, args.repeats, c == "compiled"), 1)
    out["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(out))


if __name__ == "__main__":
    run_main(main)
