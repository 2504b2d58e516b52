"""DAgger distillation of the teacher (paper, Algorithm 1).

Round 0 is behavior cloning (``bc.demonstrations`` + a fit).  Each round k = 1..K
(``algo.rounds``):

1. goals G_k: teacher-admitted goals of the task, or of a hard region
   (``algo.hard_region``: reach / bend / base-yaw thresholds, ``common.RegionGoalSampler``) in
   the rounds listed by ``algo.hard_region_rounds`` (null: every round);
2. roll out the current student pi_hat (with probability beta_k per step the teacher acts
   instead; ``algo.beta``: a number or a per-round list, default 0) for
   ``budget.dagger_episodes`` episodes, recording every visited state, including those on the
   way into a collision;
3. label every visited state through the labeller pool (a fresh teacher solve toward the
   episode's canonical q_goal), drop failed solves and count them (``algo.label_stride`` > 1
   labels only every k-th state of each episode: a budget option of the default profile, the
   paper labels every state);
4. aggregate, refit from scratch (or from pi_hat with ``fit.warm_start``), evaluate settled success on held-out rollouts
   (``budget.round_eval_episodes``, the same goals every round);
5. stop when settled success did not improve (``algo.stop_on_plateau``); pi_hat := pi_hat_k.

Run directory: ``data/round_k`` (round k's labelled states), ``data/round_k.json`` (their
counts), ``data/aggregate`` (everything so far, readable by every algorithm),
``checkpoints/round_k.pt``, ``fits/round_k.state``, ``dagger_state.json`` (completed rounds).
Every file is written atomically, so ``resume`` continues from the last completed round (or
epoch) with nothing lost or repeated.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch

from ..data import schema as S
from ..config import train_config
from ..seeds import derive
from ..policy import load_checkpoint, save_checkpoint
from . import bc
from . import common as C
from . import demos as D


def beta_for(cfg, k: int) -> float:
    """Round ``k``'s teacher mixing ``algo.beta`` (a number, or one per round: the last
    repeats)."""
    b = train_config(cfg).algo.beta
    if isinstance(b, (list, tuple)):
        return float(b[min(k - 1, len(b) - 1)])
    return float(b)


def round_sampler(cfg, ctx: C.Context, k: int):
    base = C.AdmittedGoalSampler(ctx.goal_sampler, ctx.teacher().canonicalize)
    a = train_config(cfg).algo
    region, rounds = a.hard_region, a.hard_region_rounds
    if region and (rounds is None or k in list(rounds)):
        return C.RegionGoalSampler(base, ctx.params, region), True
    return base, False


def collect_round(cfg, ctx: C.Context, actor, k: int, episode_offset: int) -> tuple:
    """Roll out ``actor`` and label every ``algo.label_stride``-th visited state.
    -> (data, stats)."""
    cfg = train_config(cfg)
    b = cfg.budget
    episodes, batch = int(b.dagger_episodes), int(b.rollout_batch)
    sampler, hard = round_sampler(cfg, ctx, k)
    beta = beta_for(cfg, k)
    rng = torch.Generator().manual_seed(derive("dagger_mix", cfg.seed, k))
    parts, done, j = [], 0, 0
    out = {"settled": 0, "collision": 0}
    bar = ctx.progress(f"round {k} rollouts", episodes)
    t0 = time.perf_counter()
    while done < episodes:
        B = min(batch, episodes - done)
        _, plant = ctx.plant(j)
        env = ctx.make_env(B, derive("dagger_env", cfg.seed, k, j), goal_sampler=sampler,
                           plant=plant)
        teacher = ctx.make_teacher() if beta > 0 else None
        ro = C.rollout(env, C.student_policy(actor), episodes_offset=episode_offset + done,
                       round_index=k, teacher=teacher, beta=beta, rng=rng)
        parts.append(D.attach_d_hat(ctx, ro.data))
        out["settled"] += int(ro.outcome["settled"].sum())
        out["collision"] += int(ro.outcome["collision"].sum())
        done += B
        j += 1
        bar.update(B)
    bar.close()
    t_roll = time.perf_counter() - t0
    data = S.cat(parts)
    visited = int(data.batch_size[0])
    stride = int(cfg.algo.label_stride)
    if stride > 1:  # label every stride-th visited state of each episode (budget option)
        data = data[(data.get(S.STEP).squeeze(-1) % stride) == 0]
    requested = int(data.batch_size[0])
    jac_on = cfg.algo.label_jacobian
    action, ok, secs, restarts, jac = D.label_states(ctx, data, f"round {k} labels", jac_on)
    data.set(S.TEACHER_ACTION, action)
    if jac is not None:
        data.set(S.LABEL_JAC, jac)
    data = data[ok]
    stats = {"round": k, "episodes": episodes, "visited": visited, "requested": requested,
             "label_stride": stride, "labelled": int(ok.sum()),
             "failed_solves": int((~ok).sum()), "labels_per_s": requested / max(secs, 1e-9),
             "label_seconds": secs, "rollout_seconds": t_roll, "beta": beta,
             "hard_region": hard, "rollout_settled": out["settled"],
             "rollout_collision": out["collision"], "worker_restarts": restarts}
    return data, stats


def run(cfg, ctx: C.Context) -> dict:
    cfg = train_config(cfg)
    run_dir = Path(ctx.run_dir)
    a = cfg.algo
    K = int(a.rounds)
    seed = int(cfg.seed)
    state_path = run_dir / "dagger_state.json"
    state = C.read_json(state_path) if ctx.resume else None
    state = state or {"completed": -1, "rounds": [], "best": None, "best_success": None,
                      "stopped": False}
    eval_seed = derive("selection", seed)
    sel = C.selection_fn(ctx, cfg, eval_seed)
    parts = []

    def load_round(k):
        return S.load_dataset(run_dir / "data" / f"round_{k}")

    # ---- round 0: demonstrations and BC
    if state["completed"] >= 0:
        parts.append(load_round(0))
    else:
        d0, _ = bc.demonstrations(cfg, ctx)
        parts.append(d0)
    for k in range(0, K + 1):
        if k <= state["completed"]:
            if k > 0:
                parts.append(load_round(k))
            continue
        if state["stopped"]:
            break
        rec = {"round": k}
        if k > 0:
            path = run_dir / "data" / f"round_{k}"
            spath = run_dir / "data" / f"round_{k}.json"
            if ctx.resume and path.exists() and spath.exists():
                dk, stats = load_round(k), C.read_json(spath)
            else:
                best_actor, _ = load_checkpoint(run_dir / "checkpoints" /
                                                f"round_{state['best']}.pt")
                dk, stats = collect_round(cfg, ctx, best_actor, k, 1_000_000 * k)
                S.save_dataset(dk, path)
                C.write_json(spath, stats)
            parts.append(dk)
            rec.update(stats)
            for key in ("labelled", "failed_solves", "labels_per_s", "rollout_settled",
                        "rollout_collision"):
                ctx.log(f"dagger/{key}", stats[key], k)
        agg = S.cat(parts)
        S.save_dataset(agg, run_dir / "data" / "aggregate")
        rec["aggregate"] = int(agg.batch_size[0])
        tag = f"round_{k}"
        select_fn = sel if cfg.fit.select == "success" else None
        init = None
        if k > 0 and cfg.fit.warm_start:
            init, _ = load_checkpoint(run_dir / "checkpoints" / f"round_{state['best']}.pt")
        actor, info = C.fit_student(ctx, cfg, agg, tag, derive("dagger_fit", seed, k), select_fn,
                                     init=init)
        ev = C.eval_student(ctx, actor, int(cfg.budget.round_eval_episodes), eval_seed,
                            goal_sampler=C.AdmittedGoalSampler(ctx.goal_sampler,
                                                               ctx.teacher().canonicalize))
        rec.update({"fit": info, "success": ev["success"]["rate"],
                    "collision": ev["collision"]["rate"]})
        save_checkpoint(actor, run_dir / "checkpoints" / f"{tag}.pt", {"info": info, "eval": ev})
        ctx.log("dagger/aggregate", rec["aggregate"], k)
        ctx.log("dagger/val_mse", info.get("val_mse"), k)
        ctx.log("dagger/heldout_success", rec["success"], k)
        ctx.log("dagger/heldout_collision", rec["collision"], k)
        improved = state["best_success"] is None or rec["success"] > state["best_success"]
        rec["improved"] = bool(improved)
        if improved:
            state["best"], state["best_success"] = k, rec["success"]
        elif a.stop_on_plateau:
            state["stopped"] = True
        state["rounds"].append(rec)
        state["completed"] = k
        C.write_json(state_path, state)
        if state["stopped"]:
            break
    best, _ = load_checkpoint(run_dir / "checkpoints" / f"round_{state['best']}.pt")
    r0 = state["rounds"][0]
    return {"actor": best, "rounds": state["rounds"], "best_round": state["best"],
            "best_heldout_success": state["best_success"], "stopped_early": state["stopped"],
            "bc_heldout_action_rms": r0["fit"].get("action_rms"),
            "aggregate": int(S.cat(parts).batch_size[0]),
            "dataset": str(run_dir / "data" / "aggregate"),
            "failed_solves": int(sum(r.get("failed_solves", 0) for r in state["rounds"])),
            "labelled": int(sum(r.get("labelled", 0) for r in state["rounds"]))}
