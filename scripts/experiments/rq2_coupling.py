"""RQ2: normalized inertial coupling of M(q) and the Coriolis share of control authority.

For each arm (``arms``, default ``[n3,n2]``) draws ``configs`` collision-free
configurations uniformly in the joint box of ``joint_limits`` (margin 0) and the length box
[L_min, L_max] (``calibration.sample_configurations``, the draw ``scripts/model_report.py``
uses), and computes on M(q) of eq. (5):

* r_ij = |M_ij| / sqrt(M_ii M_jj) (``calibration.normalized_mass_matrix``);
* per block (joint-joint, bellows-bellows, joint-bellows cross-class): min / median / max over
  the block's off-diagonal entries and configurations, and the paper's reading of the median
  with the diagonal counted (``calibration.coupling_stats``, as in docs/model.md);
* per DOF: the mean coupling to the 2N - 1 other DOFs (``coupling.dof_row_means``), whose
  mean over configurations is the paper's per-joint mean (yaw / pitch);
* the Coriolis share |C(q, q') q'|_i / authority_i (``coupling.coriolis_share``; authority
  tau_max on a joint, A P_max on a bellows) at benchmark speed.  "Benchmark speed" is the
  reference velocity of the tracking benchmarks of ``teachers.references`` (the paper does not
  give a number): (a) the single-target ramp velocity, every DOF at once
  (theta' = [0.6, 0.5, -0.5] rad/s, L' = [6, 4, 2] mm/s at N = 3), applied at every sampled
  configuration -- the headline, median over configurations of the worst DOF's share;
  (b) the five-leg benchmark's fastest ramp leg, likewise; (c) along the two reference
  trajectories themselves, q_d(t) with its backward-difference velocity, over the ramp samples.
  With ``closed_loop=true``, (d) on the plant's own (q, q') while LQR tracks each benchmark.
  C q' is quadratic in q', so the speed multiple at which the share would reach 1 % and 10 %
  of authority is sqrt(target / share).

Writes ``out`` (docs/rq2_coupling.json) and ``figure`` (.png and .pdf; the committed ones only
with ``overwrite=true``); prints one JSON object last.

    python scripts/experiments/rq2_coupling.py overwrite=true     # N = 3 and 2, 4,000 each (~5 s)
    python scripts/experiments/rq2_coupling.py arms=[n3] configs=200 out=/tmp/r.json figure=/tmp/r
"""

from __future__ import annotations

import json
import math
import pathlib
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.algos.runfiles import json_safe
from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm_n, creatable, key, parse, refuse_committed
from hybridrl.plant import calibration as C
from hybridrl.plant import coupling as K
from hybridrl.plant import presets
from hybridrl.plant.dynamics import split_state
from hybridrl.plant.kinematics import collision_report, joint_limits
from hybridrl.plant.linearize import equilibrium_state
from hybridrl.teachers.benchmarks import make_benchmark_controller
from hybridrl.teachers.closedloop import run_closed_loop
from hybridrl.teachers.references import BENCHMARKS, DT, home, reference, waypoints

# The paper's RQ2 figures (coupled-hybrid-arm.tex, "The pitch joint switches the coupling",
# N = 3).  The coupling medians are the ones calibration.PAPER holds (the calibration fits two
# of them); the Coriolis share is quoted in per cent.
PAPER = {
    "configs": 4000,
    "bellows_bellows_median": C.PAPER["coupling_bellows_bellows_median"],
    "bellows_bellows_min": C.PAPER["coupling_bellows_bellows_min"],
    "joint_joint_median": C.PAPER["coupling_joint_joint_median"],
    "cross_class_median": C.PAPER["coupling_cross_class_median"],
    "yaw_joint_mean": C.PAPER["coupling_yaw_joint_mean"],
    "pitch_joint_mean": C.PAPER["coupling_pitch_joint_mean"],
    "coriolis_share_pct": 0.118,
}
SHARE_TARGETS = (0.01, 0.10)  # fractions of authority for the speed-multiple figures


def dof_names(p) -> list:
    out = []
    for i in range(p.n):
        out += [f"th{i + 1} ({'pitch' if p.is_pitch(i) else 'yaw'})", f"L{i + 1}"]
    return out


def summary(x: torch.Tensor) -> dict:
    """min / median / max / mean / 5th and 95th percentile of a tensor (all entries)."""
    x = x.flatten().double()
    if x.numel() == 0:
        return {}
    qs = torch.quantile(x, torch.tensor([0.05, 0.95], dtype=x.dtype))
    return {"min": x.min().item(), "median": x.median().item(), "max": x.max().item(),
            "mean": x.mean().item(), "p05": qs[0].item(), "p95": qs[1].item()}


def reference_velocity(p, name: str):
    """(q_d [T, 2N], q_d' [T, 2N]) of benchmark ``name``; q_d' by backward difference from home."""
    q_d = reference(p, name)
    prev = torch.cat([home(p).unsqueeze(0), q_d[:-1]])
    return q_d, (q_d - prev) / DT


def leg_velocities(p, name: str) -> torch.Tensor:
    """Ramp velocity of each leg [legs, 2N]: (waypoint - previous waypoint) / ramp time."""
    w = waypoints(p, name)
    prev = torch.cat([home(p).unsqueeze(0), w[:-1]])
    return (w - prev) / BENCHMARKS[name]["ramp_s"]


def share_figures(p, q: torch.Tensor, qd: torch.Tensor) -> dict:
    """Coriolis share figures (per cent) of q [S, 2N] at velocity qd [2N] or [S, 2N]."""
    s = K.coriolis_share(p, q, qd)  # [S, 2N]
    worst = s.max(-1).values
    med = worst.median().item()
    out = {"worst_dof_median_pct": 100 * med,
           "worst_dof_p95_pct": 100 * torch.quantile(worst, 0.95).item(),
           "worst_dof_max_pct": 100 * worst.max().item(),
           "pooled_median_pct": 100 * s.median().item(),
           "per_dof_median_pct": (100 * s.median(0).values).tolist(),
           "per_dof_max_pct": (100 * s.max(0).values).tolist()}
    for t in SHARE_TARGETS:
        out[f"speed_multiple_for_{round(100 * t)}pct"] = math.sqrt(t / med) if med > 0 else math.inf
    return out, s


def closed_loop_share(p, name: str, controller: str = "lqr") -> dict:
    """Coriolis share on the plant's own (q, q') while ``controller`` tracks benchmark ``name``
    from home (``teachers.closedloop.run_closed_loop``): worst DOF per step, median over the
    steps where the reference moves (the ramps), and max over the run (per cent)."""
    x0, _ = equilibrium_state(p, home(p).unsqueeze(0))
    q_d, qd_d = reference_velocity(p, name)
    with tqdm(total=q_d.shape[0], desc=f"N={p.n} {controller} {name}", unit="step",
              leave=False) as bar:
        out = run_closed_loop(make_benchmark_controller(controller, p), p, x0, q_d, q_d.shape[0],
                              progress=lambda: bar.update(1))
    q, qd, _, _ = split_state(p, out["x"][1:, 0])
    s = K.coriolis_share(p, q, qd).max(-1).values
    moving = qd_d.abs().amax(-1) > 1e-9
    return {"controller": controller, "steps": q_d.shape[0],
            "ramp_median_worst_dof_pct": 100 * s[moving].median().item(),
            "max_worst_dof_pct": 100 * s.max().item(),
            "peak_speed_theta_rad_s": qd[:, 0::2].abs().max().item(),
            "peak_speed_L_mm_s": 1e3 * qd[:, 1::2].abs().max().item(),
            "colliding_steps": int(out["colliding_steps"].sum())}


def run_arm(n: int, configs: int, seed: int, chunk: int, bar, closed_loop: bool = False) -> tuple:
    """All RQ2 figures of the N-segment preset; returns (json dict, arrays for the plot)."""
    p = presets(n)
    g = torch.Generator().manual_seed(seed)
    q = C.sample_configurations(p, configs, g)
    bar.update(1)
    adj, non = collision_report(p, q)
    # acceptance of the rejection sampler: the collision-free fraction of the uniform box
    gb = torch.Generator().manual_seed(seed + 1)
    lo, hi = joint_limits(p)  # the sampler's box
    qlo = torch.tensor([v for a in zip(lo, [p.L_min] * n) for v in a], dtype=torch.float64)
    qhi = torch.tensor([v for a in zip(hi, [p.L_max] * n) for v in a], dtype=torch.float64)
    qb = qlo + (qhi - qlo) * torch.rand(configs, p.nq, dtype=torch.float64, generator=gb)
    ab, nb = collision_report(p, qb)

    r = torch.cat([C.normalized_mass_matrix(p, q[s:s + chunk]) for s in range(0, configs, chunk)])
    bar.update(1)
    cs = C.coupling_stats(p, r)
    blocks = {}
    entries = {}
    for b in K.BLOCKS:
        e = K.block_entries(p, r, b)
        entries[b] = e
        blocks[b] = summary(e)
    blocks["joint_joint"]["median_diag_counted"] = cs["coupling_joint_joint_median"]
    blocks["bellows_bellows"]["median_diag_counted"] = cs["coupling_bellows_bellows_median"]
    rowm = K.dof_row_means(r)  # [S, 2N]
    names = dof_names(p)
    per_dof = {nm: summary(rowm[:, k]) for k, nm in enumerate(names)}
    yaw = [2 * i for i in range(n) if not p.is_pitch(i)]
    pitch = [2 * i for i in range(n) if p.is_pitch(i)]

    # Coriolis share at benchmark speed
    vel_st = leg_velocities(p, "single_target")[0]
    legs5 = leg_velocities(p, "five_leg")
    fastest = int((legs5[:, 0::2].abs().max(-1).values).argmax())
    cor = {"authority": K.control_authority(p).tolist(),
           "authority_units": ["N m", "N"] * n}
    cor["single_target_ramp"], s_st = share_figures(p, q, vel_st)
    cor["single_target_ramp"]["velocity"] = vel_st.tolist()
    cor["five_leg_fastest_leg"], s_5 = share_figures(p, q, legs5[fastest])
    cor["five_leg_fastest_leg"].update(velocity=legs5[fastest].tolist(), leg=fastest + 1)
    for name in ("single_target", "five_leg"):
        q_d, qd_d = reference_velocity(p, name)
        moving = qd_d.abs().amax(-1) > 1e-9
        s = K.coriolis_share(p, q_d[moving], qd_d[moving]).max(-1).values
        cor[f"{name}_trajectory"] = {"ramp_samples": int(moving.sum()),
                                     "worst_dof_median_pct": 100 * s.median().item(),
                                     "worst_dof_max_pct": 100 * s.max().item()}
    if closed_loop:
        for name in ("single_target", "five_leg"):
            cor[f"{name}_closed_loop"] = closed_loop_share(p, name)
    # the Coriolis vector vanishes at rest and is quadratic in the speed (checked here too)
    c0 = K.coriolis_share(p, q[:64], torch.zeros(p.nq, dtype=q.dtype)).abs().max().item()
    c1 = K.coriolis_share(p, q[:64], vel_st)
    c2 = K.coriolis_share(p, q[:64], 2 * vel_st)
    quad = ((c2 - 4 * c1).abs().max() / c1.abs().max().clamp_min(1e-300)).item()
    bar.update(1)

    out = {
        "n": n, "configs": configs, "seed": seed,
        "dofs": names,
        "sampling": {"box_theta": [lo, hi], "box_L_m": [p.L_min, p.L_max],
                     "colliding_in_sample": int((adj | non).sum()),
                     "collision_free_fraction_of_box": 1.0 - (ab | nb).double().mean().item()},
        "check_normalized_in_0_1": bool(((r >= 0) & (r <= 1 + 1e-12)).all()),
        "check_diagonal_is_1": bool((torch.diagonal(r, dim1=-2, dim2=-1) == 1).all()),
        "check_coriolis_at_rest_max": c0,
        "check_coriolis_quadratic_rel_err": quad,
        "blocks": blocks,
        "coupling_stats": cs,
        "per_dof_mean_coupling": per_dof,
        "yaw_joint_mean": float(rowm[:, yaw].mean()) if yaw else None,
        "pitch_joint_mean": float(rowm[:, pitch].mean()) if pitch else None,
        "median_matrix": r.median(0).values.tolist(),
        "coriolis": cor,
    }
    arrays = {"entries": entries, "rowm": rowm, "share": s_st, "share5": s_5, "names": names,
              "p": p}
    return out, arrays


def plot(results: dict, arrays: dict, path: pathlib.Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    ns = list(arrays)
    fig, axes = plt.subplots(len(ns), 3, figsize=(15, 4.2 * len(ns)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 1.6, 1.6]})
    paper_block = {"joint_joint": PAPER["joint_joint_median"],
                   "bellows_bellows": PAPER["bellows_bellows_median"],
                   "cross_class": PAPER["cross_class_median"]}
    for row, n in enumerate(ns):
        A, R = arrays[n], results[n]
        p = A["p"]
        # (1) blocks
        ax = axes[row, 0]
        labels = ["joint-\njoint", "bellows-\nbellows", "cross-\nclass"]
        data = [A["entries"][b].flatten().numpy() for b in K.BLOCKS]
        keep = [k for k, d in enumerate(data) if d.size]
        ax.violinplot([data[k] for k in keep], positions=keep, showmedians=True, widths=0.8)
        for k in keep:
            b = K.BLOCKS[k]
            dc = R["blocks"][b].get("median_diag_counted")
            if dc is not None:
                ax.plot(k + 0.25, dc, "kx", ms=8, label="ours, median with diagonal" if k == 0 else None)
            if n == 3:
                ax.plot(k - 0.25, paper_block[b], "rD", ms=7, label="paper median" if k == 0 else None)
        if n == 3:
            ax.plot(1 - 0.25, PAPER["bellows_bellows_min"], "rv", ms=7, label="paper min")
        ax.set_xticks(range(3), labels)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel(r"$|M_{ij}|/\sqrt{M_{ii}M_{jj}}$ (off-diagonal)")
        ax.set_title(f"N = {n}: coupling per block ({R['configs']} configs)")
        ax.legend(fontsize=7, loc="upper right")
        # (2) per DOF
        ax = axes[row, 1]
        rowm = A["rowm"].numpy()
        pos = np.arange(rowm.shape[1])
        ax.boxplot([rowm[:, k] for k in pos], positions=pos, widths=0.6, whis=(5, 95),
                   showfliers=False)
        ax.plot(pos, rowm.mean(0), "ko", ms=5, label="ours, mean")
        if n == 3:
            for k in range(0, 2 * p.n, 2):
                v = PAPER["pitch_joint_mean"] if p.is_pitch(k // 2) else PAPER["yaw_joint_mean"]
                ax.plot(k + 0.3, v, "rD", ms=7,
                        label="paper mean (yaw / pitch)" if k == 0 else None)
        ax.set_xticks(pos, A["names"], fontsize=8)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel("mean coupling to the other DOFs")
        ax.set_title(f"N = {n}: per DOF")
        ax.legend(fontsize=7, loc="upper right")
        # (3) Coriolis share
        ax = axes[row, 2]
        s1 = 100 * A["share"].numpy()
        s5 = 100 * A["share5"].numpy()
        floor = 1e-6
        ax.boxplot([np.maximum(s1[:, k], floor) for k in pos], positions=pos - 0.18, widths=0.3,
                   whis=(5, 95), showfliers=False, patch_artist=True, boxprops=dict(facecolor="#9ecae1"))
        ax.boxplot([np.maximum(s5[:, k], floor) for k in pos], positions=pos + 0.18, widths=0.3,
                   whis=(5, 95), showfliers=False, patch_artist=True, boxprops=dict(facecolor="#fdae6b"))
        ax.set_yscale("log")
        ax.axhline(PAPER["coriolis_share_pct"], color="r", ls="--", lw=1,
                   label=f"paper (N = 3): {PAPER['coriolis_share_pct']} %")
        c = R["coriolis"]
        ax.axhline(c["single_target_ramp"]["worst_dof_median_pct"], color="#3182bd", ls=":",
                   label=f"ours, single-target ramp: {c['single_target_ramp']['worst_dof_median_pct']:.3f} %"
                         " (worst DOF, median)")
        ax.axhline(c["five_leg_fastest_leg"]["worst_dof_median_pct"], color="#e6550d", ls=":",
                   label=f"ours, five-leg leg {c['five_leg_fastest_leg']['leg']}: "
                         f"{c['five_leg_fastest_leg']['worst_dof_median_pct']:.3f} %")
        ax.set_xticks(pos, A["names"], fontsize=8)
        ax.set_ylabel(r"$|C(q,\dot q)\dot q|_i$ / authority$_i$ (%)")
        ax.set_title(f"N = {n}: Coriolis share at benchmark speed")
        ax.set_ylim(1e-5, None)
        h, lab = ax.get_legend_handles_labels()
        h += [Patch(facecolor="#9ecae1", edgecolor="k"), Patch(facecolor="#fdae6b", edgecolor="k")]
        lab += ["single-target ramp (box 25-75 %, whiskers 5-95 %)", "five-leg fastest leg"]
        ax.legend(h, lab, fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path.with_suffix(".png"), dpi=130)
    fig.savefig(path.with_suffix(".pdf"))
    plt.close(fig)


def _arms(v) -> str | None:
    bad = [x for x in v if x not in ARMS_ANY[1:]]
    return (f"{bad[0]!r}: coupling needs at least 2 segments; allowed: "
            f"{', '.join(ARMS_ANY[1:])}") if bad else None


@dataclass
class Keys:
    arms: list[str] = key(length=(1, None), check=_arms, default=["n3", "n2"],
                          allowed=f"a non-empty list of {', '.join(ARMS_ANY[1:])}")
    configs: int = key(ge=2, default=4000)  # collision-free configurations per arm
    seed: int = key(ge=0, default=0)  # seed of the configuration draw
    chunk: int = key(ge=1, default=500)  # configurations per mass-matrix batch
    # also the share on the plant's own velocities while LQR tracks each benchmark (about
    # 1.5 min per arm)
    closed_loop: bool = key(default=False)
    out: str = key(check=creatable, default="docs/rq2_coupling.json")  # the JSON
    figure: str = key(check=creatable, allowed="a figure stem (.png and .pdf are written)",
                      default="docs/figures/rq2_coupling")
    overwrite: bool = key(default=False)


def _check(a: dict) -> None:
    refuse_committed(a, "out")
    refuse_committed(a, "figure", *(a["figure"] + s for s in (".png", ".pdf")))


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    cfg = parse("rq2_coupling.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return None
    a = SimpleNamespace(**cfg, n=[arm_n(x) for x in cfg["arms"]])
    torch.set_num_threads(1)
    t0 = time.time()
    results, arrays = {}, {}
    with tqdm(total=3 * len(a.n), desc="rq2 coupling", unit="stage") as bar:
        for n in a.n:
            results[n], arrays[n] = run_arm(n, a.configs, a.seed, a.chunk, bar, a.closed_loop)
    plot(results, arrays, pathlib.Path(a.figure))
    out = {
        "command": "python scripts/experiments/rq2_coupling.py"
                   + "".join(" " + shlex.quote(x) for x in argv),
        "seed": a.seed, "configs": a.configs, "n": a.n,
        "paper": PAPER, "paper_n": 3,
        "reading": "blocks: min/median/max over off-diagonal entries (each pair once) and "
                   "configurations; median_diag_counted pools the block with its diagonal "
                   "(docs/model.md's reading of the paper's medians; torch.median takes the "
                   "lower middle value, so with half the entries 1 at N = 2 it is the largest "
                   "off-diagonal value below); per-DOF: mean over the 2N - 1 other DOFs; "
                   "Coriolis share: |C q'|_i / (tau_max | A P_max), headline = median over "
                   "configurations of the worst DOF at the single-target ramp velocity",
        "arms": {str(n): results[n] for n in a.n},
        "figure": [str(pathlib.Path(a.figure).with_suffix(s)) for s in (".png", ".pdf")],
        "machine": _cpu_name() + ", 1 torch thread",
        "torch": torch.__version__,
        "wall_s": time.time() - t0,
    }
    pathlib.Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(a.out).write_text(json.dumps(json_safe(out), indent=1) + "\n")
    print(json.dumps(json_safe(out)))
    return out


def _cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


if __name__ == "__main__":
    run_main(main)
