"""TD3+BC (Fujimoto & Gu 2021; TorchRL ``TD3BCLoss``) on a schema dataset, e.g. a DAgger
aggregate: the experiment the paper names as the proper test of RL fine-tuning and leaves open.

Offline: ``algo.updates`` gradient steps on ``algo.dataset_in`` (or, if null, fresh teacher
demonstrations, every episode kept).  The actor is the deterministic ``StudentActor``
(tanh(mu)), the critics twin MLPs; the actor loss is -lambda Q(s, pi(s)) + |pi(s) - a|^2 with
lambda = alpha / mean|Q|.  ``algo.bc_target``: ``executed`` uses the dataset's executed action
(plain TD3+BC), ``teacher`` replaces it by the teacher's label (the critic then evaluates the
label as if it had been executed: an approximation, exact on teacher demonstrations).
``algo.precision``: the losses' forward under bf16 autocast (``auto``/``bf16``; the critics'
output layers stay float32, ``QNet``) or float32.  ``algo.obs_norm=actor`` (default): the
critic applies the actor's input normalization.
``algo.eval_every``: every this many updates the actor is scored in closed loop on
``algo.eval_episodes`` goals of the training-side ``algo.eval_seed`` (the learning curve; the
returned actor is always the last one, offline RL does not select by online success).
Resumable per ``log_every`` block (``checkpoints/td3bc_state.pt``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded
from torchrl.modules import ValueOperator
from torchrl.objectives import SoftUpdate, TD3BCLoss

from ..config import train_config
from ..data import schema as S
from ..seeds import derive
from ..policy import save_checkpoint
from . import common as C
from . import demos as D
from .fitting import autocast, resolve_precision
from .runfiles import RunState
from .sac_her import QNet


def dataset(cfg, ctx: C.Context):
    """``algo.dataset_in``, the run's saved demos on resume, else fresh teacher demonstrations
    (``budget.demo_episodes``, kept by ``algo.demo_keep``).  -> (data, source)."""
    cfg = train_config(cfg)
    src = cfg.algo.dataset_in
    env = ctx.make_env(1, 0)
    if src:
        data = S.load_dataset(src, required=S.OFFPOLICY_KEYS)
        return S.conform(data, env.obs_dim, ctx.params.n), str(src)
    path = Path(ctx.run_dir) / "data" / "round_0"
    if ctx.resume and path.exists():
        return S.load_dataset(path), str(path)
    b = cfg.budget
    data, _ = D.teacher_demos(ctx, int(b.demo_episodes), int(cfg.seed), int(b.rollout_batch),
                              keep=cfg.algo.demo_keep)
    S.save_dataset(data, path)
    return data, str(path)


def run(cfg, ctx: C.Context) -> dict:
    cfg = train_config(cfg)
    a = cfg.algo
    n = ctx.params.n
    data, source = dataset(cfg, ctx)
    if a.bc_target == "teacher":
        data = data.clone()
        data.set(S.ACTION, data.get(S.TEACHER_ACTION).clone())
    obs_dim = data.get(S.OBS).shape[-1]
    torch.manual_seed(int(cfg.seed))
    actor = C.new_student(cfg, obs_dim, n)
    actor.set_normalization(data.get(S.OBS))
    spec = Bounded(low=-torch.ones(2 * n), high=torch.ones(2 * n), shape=(2 * n,))
    pol = TensorDictModule(actor, in_keys=["observation"], out_keys=["action"])
    # obs_norm=actor: the critic applies the actor's input normalization (the dataset's
    # statistics); raw SI inputs left the SAC critics blind to centimetre goal errors
    feats = actor if a.obs_norm == "actor" else None
    q = ValueOperator(QNet(obs_dim, 2 * n, a.critic_widths, features=feats),
                      in_keys=["observation", "action"])
    loss = TD3BCLoss(pol, q, action_spec=spec, alpha=float(a.alpha),
                     policy_noise=float(a.policy_noise), noise_clip=float(a.noise_clip),
                     loss_function="l2")
    loss.make_value_estimator(gamma=float(a.gamma))
    target = SoftUpdate(loss, tau=float(a.tau))
    lr = float(a.lr)
    opt_a = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=lr)
    opt_q = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=lr)
    run_dir = Path(ctx.run_dir)
    ck = run_dir / "checkpoints" / "td3bc_state.pt"
    st = {"updates": 0, "history": [], "curve": []}
    eval_every = int(a.eval_every)

    def evaluate_now():  # the learning curve: closed-loop success of the current actor
        actor.eval()
        r = C.eval_student(ctx, actor, int(a.eval_episodes), int(a.eval_seed),
                           batch=int(a.eval_episodes))
        actor.train()
        pt = {"updates": st["updates"], "success": r["success"]["rate"],
              "collision": r["collision"]["rate"]}
        st["curve"].append(pt)
        ctx.log("td3bc/eval_success", pt["success"], st["updates"])
        ctx.log("td3bc/eval_collision", pt["collision"], st["updates"])

    run_state = RunState(ck, loss=loss, opt_a=opt_a, opt_q=opt_q)

    def save_state():  # the run state a resume continues from
        run_state.save(st)

    st, _ = run_state.load(st, ctx.resume)
    batch_keys = [S.OBS, S.ACTION, ("next", S.OBS), ("next", S.REWARD), ("next", S.DONE),
                  ("next", S.TERMINATED)]
    flat = data.select(*batch_keys)
    M = int(flat.batch_size[0])
    U, bs, every = int(a.updates), int(a.batch_size), int(a.log_every)
    delay = int(a.policy_delay)
    precision = resolve_precision(a.precision, torch.device("cpu"))
    bar = ctx.progress("td3bc updates", U)
    bar.update(st["updates"])
    while st["updates"] < U:
        if eval_every and (not st["curve"] or st["updates"] - st["curve"][-1]["updates"]
                           >= eval_every):
            evaluate_now()
        g = torch.Generator().manual_seed(derive("td3bc_batch", cfg.seed, st["updates"]))
        block = []
        n_block = min(every, U - st["updates"])
        if eval_every:  # blocks end at the curve's points
            n_block = min(n_block, eval_every - st["updates"] % eval_every)
        for _ in range(n_block):
            idx = torch.randint(M, (bs,), generator=g)
            with autocast(precision, torch.device("cpu")):
                out = loss(flat[idx])
            upd_actor = st["updates"] % delay == 0
            opt_q.zero_grad(set_to_none=True)
            opt_a.zero_grad(set_to_none=True)
            out["loss_qvalue"].backward(retain_graph=upd_actor)
            rec = {"loss_qvalue": float(out["loss_qvalue"].detach()),
                   "bc_loss": float(out["bc_loss"].detach())}
            if upd_actor:  # the actor loss sees detached critic parameters
                out["loss_actor"].backward()
                rec["loss_actor"] = float(out["loss_actor"].detach())
            opt_q.step()
            if upd_actor:
                opt_a.step()
                target.step()
            block.append(rec)
            st["updates"] += 1
            bar.update(1)
        keys = sorted({k for r in block for k in r})
        summ = {k: float(np.mean([r[k] for r in block if k in r])) for k in keys}
        summ["updates"] = st["updates"]
        st["history"].append(summ)
        for k, v in summ.items():
            ctx.log(f"td3bc/{k}", v, st["updates"])
        save_state()
    bar.close()
    if eval_every and (not st["curve"] or st["curve"][-1]["updates"] < st["updates"]):
        evaluate_now()
        save_state()
    actor.eval()
    path = run_dir / "checkpoints" / "td3bc.pt"
    save_checkpoint(actor, path, {"source": source})
    with torch.no_grad():
        rms = float(((actor(data.get(S.OBS)) - data.get(S.TEACHER_ACTION)) ** 2).mean().sqrt())
    return {"actor": actor, "dataset_in": source, "transitions": M, "updates": st["updates"],
            "last": st["history"][-1] if st["history"] else {}, "curve": st["curve"],
            "action_rms_vs_teacher": rms, "precision": precision, "checkpoint": str(path)}
