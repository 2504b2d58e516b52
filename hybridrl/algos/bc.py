"""Behavior cloning on settled teacher rollouts (paper, "Distillation with DAgger", and
Algorithm 1, lines 1-3).

Collects ``budget.demo_episodes`` teacher episodes on teacher-admitted goals (or reads a schema
dataset from ``algo.dataset_in``), keeps the settled ones, relabels their states with fresh
teacher solves (``algo.demo_labels``: ``relabel``, the default, or ``executed``: the held
closed-loop commands; see ``relabel``; or ``fresh``: the fresh-solve demonstrator of
``demos.FreshTeacher``, whose actions are their own labels, with DART noise
``algo.demo_noise``; a ``dataset_in`` written by a run that relabelled, e.g. a
DAgger aggregate, already holds fresh solves and is kept), fits a fresh student
(``common.fit_student``: MSE on tanh(mu), hold-phase weight) and reports the action error on the
held-out teacher states (the validation episodes) beside the held-out settled success.

Run directory: ``data/round_0`` (the demonstrations, schema dataset), ``fits/bc.state``
(per-epoch fit state), ``checkpoints/bc.pt``, ``bc_state.json`` (completed stages).
"""

from __future__ import annotations

from pathlib import Path

from ..data import schema as S
from ..policy import load_checkpoint, save_checkpoint
from . import common as C
from . import demos as D
from ..config import train_config
from ..seeds import derive


def demonstrations(cfg, ctx: C.Context) -> tuple:
    """The round-0 dataset: ``algo.dataset_in`` if given, the run's saved demos on resume,
    else fresh teacher rollouts (saved atomically to ``data/round_0``).  ``cfg.algo``: the
    demonstration keys of ``DemoConfig`` (BC, DAgger).  -> (data, stats)."""
    cfg = train_config(cfg)
    a, b = cfg.algo, cfg.budget
    path = Path(ctx.run_dir) / "data" / "round_0"
    stats_path = Path(ctx.run_dir) / "data" / "round_0.json"
    src = a.dataset_in
    if src:
        obs_dim = ctx.make_env(1, 0).obs_dim
        data = S.conform(S.load_dataset(src, required=S.SUPERVISED_KEYS), obs_dim, ctx.params.n)
        stats = {"source": str(src), "transitions": int(data.batch_size[0])}
    elif ctx.resume and path.exists() and stats_path.exists():
        data, stats = S.load_dataset(path), C.read_json(stats_path)
        return data, stats
    mode, jac = a.demo_labels, a.label_jacobian  # pipeline.validate: jac needs fresh labels
    if not src:
        data, stats = D.teacher_demos(ctx, int(b.demo_episodes), int(cfg.seed),
                                      int(b.rollout_batch), keep=a.demo_keep,
                                      fresh=mode == "fresh",
                                      noise=float(a.demo_noise or 0.0),  # null: no noise
                                      max_steps=b.demo_max_steps,
                                      jacobian=mode == "fresh" and jac)
        if mode == "fresh":
            stats.update(demo_labels="fresh", fresh_labels=True)
    elif mode == "fresh":
        mode = "relabel"  # a given dataset's states get fresh solves
    if (src and mode == "relabel" and _fresh_labels(Path(src))
            and (ctx.estimator is None) == (S.D_HAT not in data.keys())):
        # a DAgger aggregate (or demos) whose every label is already a fresh solve of this kind
        # of teacher: relabelling would repeat the same solves
        mode = "kept"
        stats.update(demo_labels="kept", fresh_labels=True)
    if mode == "relabel" and int(data.batch_size[0]) > 0:
        data, rel = relabel(ctx, data, jacobian=jac)
        stats.update(rel)
    S.save_dataset(data, path)
    C.write_json(stats_path, stats)
    for k in ("settled", "collision", "transitions"):
        if k in stats:
            ctx.log(f"demos/{k}", stats[k], 0)
    return data, stats


def _fresh_labels(src: Path) -> bool:
    """Whether a dataset written by a DAgger/BC run (``<run>/data/aggregate`` or ``round_k``)
    carries fresh teacher solves only: its run relabelled the demonstrations (every DAgger
    round's labels are fresh solves)."""
    info = C.read_json(src.parent / "round_0.json") if src.parent.name == "data" else None
    return bool(info) and (info.get("demo_labels") == "relabel" or bool(info.get("fresh_labels")))


def relabel(ctx: C.Context, data, jacobian: bool = False) -> tuple:
    """Replace the demonstrations' teacher actions by the labeller's fresh solves at the same
    states, so that round 0 carries the same function as every DAgger round.

    The closed-loop teacher holds its outer command for Ts = 20 ms (4 env steps), so an executed
    demo action is the solve of up to 3 steps earlier: a function of the state *and* the hold
    phase, which the student does not observe.  The fresh solve is a function of (x, q_goal)
    alone (and, run every step, settles 100 of 100 admitted N = 2 goals against 95 for the held
    teacher: docs/results.md).  The executed action stays in ``action``.  -> (data, stats).
    """
    missing = [k for k in (S.STATE, S.GOAL_Q) if k not in data.keys()]
    if missing:
        raise ValueError(f"algo.demo_labels='relabel' needs the dataset keys {missing} (the "
                         "plant state and the canonical goal); use demo_labels=executed")
    old = data.get(S.TEACHER_ACTION).clone()
    action, ok, secs, restarts, jac = D.label_states(ctx, data, "demo labels", jacobian)
    gap = (action - old.float())[ok]
    data = data.clone()
    data.set(S.TEACHER_ACTION, action)
    if jac is not None:
        data.set(S.LABEL_JAC, jac)
    data = data[ok]
    stats = {"demo_labels": "relabel", "fresh_labels": True,
             "relabel_failed_solves": int((~ok).sum()),
             "relabel_rms_vs_executed": float(gap.pow(2).mean().sqrt()) if len(gap) else None,
             "relabel_seconds": secs, "transitions": int(data.batch_size[0])}
    return data, stats


def run(cfg, ctx: C.Context) -> dict:
    """BC: demonstrations, one fit, held-out figures.  Returns the summary (with ``actor``)."""
    cfg = train_config(cfg)
    run_dir = Path(ctx.run_dir)
    data, stats = demonstrations(cfg, ctx)
    ck = run_dir / "checkpoints" / "bc.pt"
    state = C.read_json(run_dir / "bc_state.json", {}) if ctx.resume else {}
    if state.get("fit_done") and ck.exists():
        actor, saved = load_checkpoint(ck)
        info = saved["info"]
    else:
        sel = C.selection_fn(ctx, cfg, derive("selection", cfg.seed)) \
            if cfg.fit.select == "success" else None
        actor, info = C.fit_student(ctx, cfg, data, "bc", int(cfg.seed), sel)
        save_checkpoint(actor, ck, {"info": info})
        C.write_json(run_dir / "bc_state.json", {"fit_done": True})
    ctx.log("bc/heldout_action_rms", info.get("action_rms"), 0)
    return {"actor": actor, "demos": stats, "fit": info,
            "heldout_action_rms": info.get("action_rms"),
            "dataset": str(run_dir / "data" / "round_0"), "checkpoint": str(ck)}
