# docs/figures/rollout_n3.gif was made with this command (from the repository root, one core):
#   OMP_NUM_THREADS=1 taskset -c 0 python scripts/rollout_demo.py policy=models/n3_widened_student.onnx out=docs/figures/rollout_n3.gif
#   (to redraw it now add overwrite=true: a committed file is replaced only when told)
"""See the arm: an exported policy reaching goals in closed loop on the plant, as a 3-D GIF.

    python scripts/rollout_demo.py                      # the committed N = 3 student, 3 goals
    python scripts/rollout_demo.py policy=models/n2_dagger_student.onnx goals=2 seed=2000
    python scripts/rollout_demo.py goals=1 fps=8 size=320 out=/tmp/one_goal.gif

The policy is loaded and wrapped as ``scripts/evaluate.py`` does (its ``parse`` / ``build``: the
export's N, task and observation options, ``hybridrl.policy.load_policy``); the goals are the
first ``goals`` episodes of ``scripts/evaluate.py policy=... episodes=<goals> seed=<seed>`` (the
same env seeding as ``hybridrl.eval.protocol.evaluate``), each run from home until the protocol
ends it: *settled* (end effector within ``tol`` = 10 mm of the goal for ``settle_steps`` = 20
consecutive 5 ms steps, the env's own flags), a collision, divergence, or the 500-step timeout.

Each frame draws the rigid housings (dark cylinders), the bellows (orange cylinders of the plate
radius whose length is the bellows' L), the end-effector offset, the end-effector trail, the goal
with a sphere of the tolerance radius (grey outside it, light green inside, solid green once
settled), and a line with the time, the distance in mm, the in-tolerance streak and the outcome;
a strip below plots the distance (log scale) with the tolerance, the in-tolerance streak (light)
and the settle window (darker, once settled).  Points come from ``hybridrl.plant.kinematics``
(``segment_frames``, ``bellows_axes``, ``forward_kinematics``).

Keys (Hydra-style ``key=value``):
  policy  an exported ``.onnx`` / ``.pt2`` / ``.json`` policy (default: the committed N = 3
          student, ``models/n3_widened_student.onnx``)
  out     the GIF to write (default: ``outputs/rollout_demo/<date_time>/rollout.gif``, a new run
          directory, so that committed figures are only written when named)
  seed    goal seed (default 1000, an evaluation seed)
  goals   number of goal episodes, shown one after another (default 3)
  task    raw | narrow | widened (default: the export's task)
  fps     GIF frames per second (default 12)
  speed   playback speed relative to real time (default 0.25: a frame every
          speed / (fps dt) ~ 4 steps of 5 ms; the last step of an episode is always drawn)
  hold    seconds the last frame of each episode is held (default 1.0)
  size    GIF width and height in pixels (default 480)
  overwrite  true: replace a committed file at out (default: refuse)
Bad input (a key, a value, the policy file) is refused before any work, in one line, exit
status 2.  Progress goes to stderr; the last stdout line is one JSON object (the file, its
frames, per goal the outcome, steps and final distance).
"""

import datetime
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from hybridrl.cli import args as cli_args
from hybridrl.cli import run_main
from hybridrl.config import ConfigError, key, refuse_bad_input

ROOT = Path(__file__).resolve().parents[1]
PROG = "rollout_demo.py"
DEFAULT_POLICY = str(ROOT / "models" / "n3_widened_student.onnx")  # the committed N = 3 student
RUN_ROOT = "outputs/rollout_demo"


def _gif(v) -> str | None:
    if v is None:
        return None
    if str(v).lower().endswith(".gif"):
        return None
    return "must end in .gif (null: a new run directory)"


@dataclass
class RolloutDemoConfig:
    """The keys of scripts/rollout_demo.py (checked by ``hybridrl.config.check``)."""
    policy: str = key(allowed="the path of an exported .onnx / .pt2 / .json policy",
                      default=DEFAULT_POLICY)
    out: Optional[str] = key(check=_gif, null=f"{RUN_ROOT}/<date_time>/rollout.gif",
                             default=None)
    seed: int = key(ge=0, default=1000)
    goals: int = key(ge=1, le=20, default=3)
    task: Optional[str] = key(choices=("raw", "narrow", "widened"), null="the export's task",
                              default=None)
    fps: int = key(ge=1, le=50, default=12)
    speed: float = key(gt=0, le=10, default=0.25)
    hold: float = key(ge=0, le=10, default=1.0)
    size: int = key(ge=100, le=1200, default=480)
    overwrite: bool = key(default=False)


def _check(cfg: dict) -> None:
    if cfg["policy"] == "teacher":
        raise ConfigError("policy='teacher': this demo draws an exported policy (a .onnx / .pt2 "
                          "/ .json file); score the teacher with scripts/evaluate.py")
    cli_args.refuse_committed(cfg, "out", cfg["out"])


def parse(argv) -> dict | None:
    """``key=value`` arguments -> the checked config (``BadInput`` naming the key; None after
    ``--help``)."""
    return cli_args.parse(PROG, RolloutDemoConfig, argv, __doc__, _check)


def build(cfg: dict):
    """(arm params, plant params, task, protocol policy, goal sampler, env kwargs, meta) as
    ``scripts/evaluate.py``'s ``build`` makes them for this policy and task."""
    from hybridrl import evaluation as ev

    argv = [f"policy={cfg['policy']}", "threads=1"]
    if cfg["task"] is not None:
        argv.append(f"task={cfg['task']}")
    return ev.build(ev.parse(argv))


def rollout(pol, plant, sampler, env_kwargs: dict, goals: int, seed: int,
            max_steps: int = 500) -> tuple[list, dict]:
    """The first ``goals`` episodes of ``hybridrl.eval.protocol.evaluate(pol, plant,
    episodes=goals, seed=seed, goal_sampler=sampler, env_kwargs=env_kwargs)`` (one batch, the
    same env seed), recorded step by step until each ends.  Returns (episodes, protocol) with
    per episode numpy arrays ``q`` [T+1, 2N], ``p_ee`` [T+1, 3], ``dist`` [T+1] (m),
    ``in_tol`` [T+1] (the env's in-tolerance streak), ``settled`` [T+1] (the env's flag),
    ``p_goal`` [3], ``outcome`` and ``steps`` T; protocol: {"tol", "settle_steps", "dt"}."""
    import numpy as np
    import torch

    from hybridrl.envs.goal_env import HybridArmEnv
    from hybridrl.eval.protocol import COLLISION, DIVERGED, OUTCOMES, SETTLED, TIMEOUT
    from hybridrl.plant.dynamics import split_state

    kw = dict(env_kwargs)
    kw.setdefault("action_mode", getattr(pol, "action_mode", "normalized"))
    gen = torch.Generator().manual_seed(int(seed))
    env = HybridArmEnv(plant, batch_size=goals, max_steps=max_steps, goal_sampler=sampler,
                       seed=int(torch.randint(0, 2**62, (1,), generator=gen)), **kw)
    td = env.reset()
    pol.reset(td)
    rec = {k: [] for k in ("q", "p_ee", "dist", "in_tol", "settled")}

    def record(t):
        q, _, _, _ = split_state(plant, t.get("state").double())
        rec["q"].append(q.numpy())
        rec["p_ee"].append(t.get("achieved_goal").double().numpy())
        rec["dist"].append(t.get("dist").squeeze(-1).double().numpy())
        rec["in_tol"].append(t.get("in_tol_steps").squeeze(-1).numpy())
        rec["settled"].append(t.get("settled").squeeze(-1).numpy())

    record(td)
    p_goal = td.get("desired_goal").double().numpy()
    alive = torch.ones(goals, dtype=torch.bool)
    outcome = torch.full((goals,), TIMEOUT, dtype=torch.long)
    steps = torch.full((goals,), max_steps, dtype=torch.long)
    with torch.no_grad():
        for t in range(max_steps):
            td.set("action", pol.act(td).to(env.dtype))
            out = env.step(td).get("next")
            record(out)
            settled = out.get("settled").squeeze(-1)
            coll = out.get("collision").squeeze(-1)
            div = out.get("diverged").squeeze(-1)
            code = torch.where(settled, SETTLED, torch.where(coll, COLLISION,
                                                             torch.where(div, DIVERGED, TIMEOUT)))
            ended = alive & (settled | coll | div)
            outcome = torch.where(ended, code, outcome)
            steps = torch.where(ended, torch.full_like(steps, t + 1), steps)
            alive &= ~ended
            if not alive.any():
                break
            td = out
    arr = {k: np.stack(v) for k, v in rec.items()}  # [T_run + 1, goals, ...]
    episodes = []
    for i in range(goals):
        T = int(steps[i])
        ep = {k: v[:T + 1, i] for k, v in arr.items()}
        ep.update(p_goal=p_goal[i], outcome=OUTCOMES[int(outcome[i])], steps=T)
        episodes.append(ep)
    return episodes, {"tol": env.tol, "settle_steps": env.settle_steps, "dt": plant.dt}


def arm_geometry(p, q):
    """Drawing points of configuration q [2N] (m, numpy): (housings [(bottom, top, R)] per
    segment, bellows [(bottom, top, R)] per segment, end effector (last plate, p_ee)); the
    housing runs from the revolute joint to the bellows' bottom plate, the bellows from there
    to its top plate (length L_i)."""
    import numpy as np
    import torch

    from hybridrl.plant.kinematics import bellows_axes, forward_kinematics, segment_frames

    qt = torch.as_tensor(np.asarray(q, dtype=np.float64))
    R, o_rev, o_plate = segment_frames(p, qt)
    bottom, top = bellows_axes(p, qt)
    housings = [(o_rev[i].numpy(), bottom[i].numpy(), R[i].numpy()) for i in range(p.n)]
    bellows = [(bottom[i].numpy(), top[i].numpy(), R[i].numpy()) for i in range(p.n)]
    return housings, bellows, (o_plate[-1].numpy(), forward_kinematics(p, qt).numpy())


def _cylinder(a, b, R, radius, n_around: int = 14, n_along: int = 2):
    """Surface grids (X, Y, Z) [n_along, n_around + 1] of a cylinder of ``radius`` from a to b
    (its cross-section in the x-y plane of the segment frame R)."""
    import numpy as np

    phi = np.linspace(0, 2 * np.pi, n_around + 1)
    s = np.linspace(0.0, 1.0, n_along)
    ring = radius * (np.cos(phi)[:, None] * R[:, 0] + np.sin(phi)[:, None] * R[:, 1])  # [K, 3]
    pts = a + s[:, None, None] * (b - a) + ring[None]  # [n_along, K, 3]
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _frame_steps(T: int, stride: int) -> list[int]:
    """The env steps drawn of an episode of T steps: every ``stride``-th and the last."""
    ts = list(range(0, T + 1, stride))
    return ts if ts[-1] == T else ts + [T]


def frame_plan(episodes: list, fps: int, speed: float, hold: float, dt: float) -> dict:
    """Which steps become frames: stride (env steps per frame), per episode the steps drawn,
    and how many times its last frame is repeated (``hold`` s)."""
    stride = max(1, int(round(speed / (fps * dt))))
    return {"stride": stride, "steps": [_frame_steps(ep["steps"], stride) for ep in episodes],
            "hold_frames": int(round(hold * fps))}


def animate(p, episodes: list, protocol: dict, out, fps: int = 12, speed: float = 0.25,
            hold: float = 1.0, size: int = 480, title: str = "", progress=None) -> dict:
    """Draw ``episodes`` (from ``rollout``) one after another into the GIF ``out`` (matplotlib's
    PillowWriter).  progress: optional callable(n_frames).  Returns the plan and frame counts:
    ``grabbed`` frames written, ``distinct`` = the frames of the GIF (Pillow merges the repeated
    hold frames into the last one, adding their durations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.animation import PillowWriter
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from mpl_toolkits.mplot3d import proj3d

    tol, settle, dt = protocol["tol"], protocol["settle_steps"], protocol["dt"]
    plan = frame_plan(episodes, fps, speed, hold, dt)
    geo = [[arm_geometry(p, ep["q"][t]) for t in ts] for ep, ts in zip(episodes, plan["steps"])]
    # one cube for every frame: the arm, the trails, the goals, the base
    pts = [np.zeros((1, 3))]
    for ep, g in zip(episodes, geo):
        pts += [ep["p_ee"], ep["p_goal"][None]]
        for housings, bellows, (plate, ee) in g:
            pts += [np.stack([a for a, _, _ in housings + bellows] + [plate, ee])]
    pts = np.concatenate(pts) * 1e3
    lo, hi = pts.min(0), pts.max(0)
    c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 1e3 * p.R_plate
    z0 = min(lo[2] - 1e3 * p.R_plate, 0.0)

    dpi = 100
    fig = plt.figure(figsize=(size / dpi, size / dpi), dpi=dpi)
    ax = fig.add_axes((0.0, 0.22, 1.0, 0.70), projection="3d")
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(z0, z0 + 2 * r)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=18, azim=-55)
    # draw order by hand: the arm's cylinders by their depth (nearest last), the goal, its
    # sphere and the trail above them (never hidden behind the arm)
    ax.computed_zorder = False
    M = ax.get_proj()

    def depth_order(point_mm) -> float:
        return 10.0 - float(proj3d.proj_transform(*point_mm, M)[2])

    fs = max(5.0, 7.0 * size / 480)
    for setl, lab in ((ax.set_xlabel, "x (mm)"), (ax.set_ylabel, "y (mm)"),
                      (ax.set_zlabel, "z (mm)")):
        setl(lab, fontsize=fs, labelpad=-6)
    ax.tick_params(labelsize=fs * 0.8, pad=-2)
    fig.text(0.02, 0.975, title, fontsize=fs, va="top")
    status = fig.text(0.02, 0.935, "", fontsize=fs, va="top", family="monospace")
    verdict = fig.text(0.98, 0.935, "", fontsize=fs * 1.2, va="top", ha="right", weight="bold")
    ax.scatter([0], [0], [0], color="k", marker="s", s=12, zorder=depth_order((0.0,) * 3))
    # the distance strip (log scale) with the tolerance
    sx = fig.add_axes((0.12, 0.06, 0.84, 0.15))
    d_max = max(float(ep["dist"].max()) for ep in episodes) * 1e3
    t_max = max(ep["steps"] for ep in episodes) * dt
    sx.set_xlim(0, t_max)
    sx.set_ylim(max(0.5, 0.5 * min(float(ep["dist"].min()) for ep in episodes) * 1e3),
                d_max * 1.5)
    sx.set_yscale("log")
    sx.axhline(tol * 1e3, color="C2", lw=0.8, ls="--")
    sx.text(t_max, tol * 1e3, f" {tol * 1e3:g} mm", fontsize=fs * 0.8, color="C2", va="bottom",
            ha="right")
    sx.set_xlabel("t (s)", fontsize=fs, labelpad=1)
    sx.set_ylabel("distance (mm)", fontsize=fs * 0.9)
    sx.tick_params(labelsize=fs * 0.8, pad=1)
    (dline,) = sx.plot([], [], color="C0", lw=1.0)
    fig.legend(handles=[Patch(color="0.25", label="rigid housing"),
                        Patch(color="C1", label="bellows (length L)"),
                        Line2D([], [], color="C0", lw=1.2, label="end-effector trail"),
                        Line2D([], [], color="C2", marker="o", ls="", alpha=0.6,
                               label=f"goal, {tol * 1e3:g} mm sphere")],
               loc="upper left", bbox_to_anchor=(0.01, 0.90), fontsize=fs * 0.85, frameon=False)

    state = {"dyn": [], "static": []}

    def clear(which):
        for a in state[which]:
            a.remove()
        state[which] = []

    grabbed = 0
    writer = PillowWriter(fps=fps)
    with writer.saving(fig, str(out), dpi):
        for i, (ep, ts, g) in enumerate(zip(episodes, plan["steps"], geo)):
            clear("static")
            gm = ep["p_goal"] * 1e3
            state["static"].append(ax.scatter(*gm, color="C2", marker="+", s=30 * size / 480,
                                              depthshade=False, zorder=100))
            u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 13), np.linspace(0, np.pi, 7))
            rs = tol * 1e3
            sphere = ax.plot_surface(gm[0] + rs * np.cos(u) * np.sin(v),
                                     gm[1] + rs * np.sin(u) * np.sin(v),
                                     gm[2] + rs * np.cos(v), color="0.6", alpha=0.35,
                                     linewidth=0, shade=False, zorder=101)
            state["static"].append(sphere)
            for j, t in enumerate(ts):
                clear("dyn")
                housings, bellows, (plate, ee) = g[j]
                for parts, radius, color in ((housings, p.r_motor, "0.25"),
                                             (bellows, p.R_plate, "C1")):
                    for a, b, Rm in parts:
                        X, Y, Z = _cylinder(a * 1e3, b * 1e3, Rm, radius * 1e3)
                        state["dyn"].append(ax.plot_surface(
                            X, Y, Z, color=color, linewidth=0, shade=True, alpha=0.95,
                            zorder=depth_order((a + b) * 500.0)))
                pe, pp = ee * 1e3, plate * 1e3
                state["dyn"] += ax.plot(*zip(pp, pe), color="0.1", lw=1.5, zorder=98)
                state["dyn"].append(ax.scatter(*pe, color="k", s=8, depthshade=False,
                                               zorder=99))
                trail = ep["p_ee"][:t + 1] * 1e3
                state["dyn"] += ax.plot(trail[:, 0], trail[:, 1], trail[:, 2], color="C0",
                                        lw=1.2, zorder=102)
                d, k, done = float(ep["dist"][t]), int(ep["in_tol"][t]), bool(ep["settled"][t])
                sphere.set_facecolor("C2" if done else ("#8fd18f" if d < tol else "0.6"))
                sphere.set_alpha(0.8 if done else 0.35)
                dline.set_data(np.arange(t + 1) * dt, np.maximum(ep["dist"][:t + 1] * 1e3, 1e-3))
                if k > 0:  # the in-tolerance streak; once settled, the settle window
                    state["dyn"].append(sx.axvspan((t - min(k, settle) + 1) * dt, t * dt,
                                                   color="C2", alpha=0.35 if done else 0.15,
                                                   lw=0))
                status.set_text(f"goal {i + 1}/{len(episodes)}  t = {t * dt:5.3f} s  "
                                f"d = {d * 1e3:6.1f} mm  in tol {min(k, settle):2d}/{settle}")
                last = t == ep["steps"]
                if done:
                    verdict.set_text("settled")
                    verdict.set_color("C2")
                elif last and ep["outcome"] != "settled":
                    verdict.set_text(ep["outcome"])
                    verdict.set_color("C3")
                else:
                    verdict.set_text("")
                reps = 1 + (plan["hold_frames"] if last else 0)
                for _ in range(reps):
                    writer.grab_frame()
                grabbed += reps
                if progress is not None:
                    progress(1)
    plt.close(fig)
    distinct = sum(len(ts) for ts in plan["steps"])
    return {**plan, "grabbed": grabbed, "distinct": distinct,
            "duration_s": grabbed * int(1000 / fps) / 1000}


def default_out() -> Path:
    """A new run directory's GIF: outputs/rollout_demo/<date_time>/rollout.gif."""
    stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    return Path(RUN_ROOT) / stamp / "rollout.gif"


def main(argv=None):
    """Bad input (a key, a value, the policy file) raises ``BadInput`` before any work: exit
    status 2 and one line naming it (``HYBRIDRL_DEBUG=1``: the traceback instead)."""
    import time

    t0 = time.perf_counter()
    cfg = parse(argv)  # before torch is imported
    if cfg is None:
        return None
    with refuse_bad_input(PROG):
        import torch
        from tqdm import tqdm

        torch.set_num_threads(1)
        p, plant, task, pol, sampler, env_kwargs, meta = build(cfg)
    out = Path(cfg["out"]) if cfg["out"] else default_out()
    out.parent.mkdir(parents=True, exist_ok=True)
    episodes, protocol = rollout(pol, plant, sampler, env_kwargs, int(cfg["goals"]),
                                 int(cfg["seed"]))
    plan = frame_plan(episodes, cfg["fps"], cfg["speed"], cfg["hold"], protocol["dt"])
    title = (f"{Path(cfg['policy']).name}: N = {p.n}, {task} task, goal seed {cfg['seed']}, "
             f"{cfg['speed']:g}x real time")
    with tqdm(total=sum(len(ts) for ts in plan["steps"]), desc="frames", unit="frame",
              file=sys.stderr) as bar:
        res = animate(p, episodes, protocol, out, fps=cfg["fps"], speed=cfg["speed"],
                      hold=cfg["hold"], size=cfg["size"], title=title, progress=bar.update)
    summary = {
        "out": str(out), "bytes": out.stat().st_size, "config": cfg, "meta": meta,
        "task": task, "protocol": protocol,
        "frames": res["distinct"], "grabbed": res["grabbed"], "stride": res["stride"],
        "duration_s": res["duration_s"],
        "episodes": [{"outcome": ep["outcome"], "steps": ep["steps"],
                      "final_dist_mm": 1e3 * float(ep["dist"][-1]),
                      "p_goal_m": [float(v) for v in ep["p_goal"]]} for ep in episodes],
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    print(json.dumps(summary, default=float))
    return summary


if __name__ == "__main__":
    run_main(main)
