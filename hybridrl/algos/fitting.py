"""The supervised fit of the student (paper, "Distillation with DAgger").

Loss: weighted MSE of tanh(mu) against the teacher's labels clipped to +-0.999, Adam 1e-3,
batches of 2048, hold-phase weight 1 + w_h on samples within 10 mm of the goal.  Beyond the
paper (all in ``conf/config.yaml``'s ``fit`` section):

* ``fit.precision``: ``bf16`` runs the forward and backward passes under CPU autocast to
  bfloat16 (oneDNN puts the GEMMs on the CPU's AMX tiles; weights, Adam state and the loss stay
  fp32), ``fp32`` the plain fit, ``auto`` bf16 where the CPU has native bf16 (AMX or
  AVX512-BF16) and fp32 elsewhere.  On a CUDA device ``bf16`` autocasts there.  Exports and
  evaluation always run the fp32 weights.
* ``fit.threads``: torch intra-op threads during the fit (null: every core; the labeller pool
  is idle while the student fits), restored afterwards.
* ``fit.warm_start``: start a DAgger round's fit from the previous round's student instead of a
  fresh initialization, with the input normalization re-estimated on the new aggregate and
  folded into the first layer so that the warm network computes the same function
  (``warm_start_from``).

* ``fit.tube_radius`` r > 0: sensitivity-guided (tube) augmentation (Tagliabue & How 2023,
  with the MPC's own sensitivities instead of an ancillary controller).  Every training batch
  is doubled by perturbed neighbours of its states, dx ~ N(0, diag(r sigma)^2) on the slow
  state x_slow with sigma = (0.02 rad, 0.2 rad/s, 2 mm, 0.02 m/s) per segment, the end-effector
  block of the observation recomputed by forward kinematics, and labelled with the first-order
  model of the fresh solve, clip(a + J dx) (J: the label's Jacobian ``label_jac``, the KKT
  sensitivity of the QP with its active set fixed).  A new draw every step, so no neighbour is
  seen twice.  Within r = 1 the first-order label matches a fresh solve within 0.02 for 87 %
  of neighbours (../shared/studies/sensitivity_probe.md); ``fit.tube_weight`` weighs the
  neighbours' loss against the labelled states'.

``bench_fit.py`` times ``train_step`` for each precision and thread count.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDict

from ..config import train_config
from ..data import schema as S
from ..seeds import derive
from ..layouts import ObsLayout
from ..policy import StudentActor
from ..sysinfo import cpu_info
from .runfiles import RunState

PRECISIONS = ("auto", "bf16", "fp32")


# ----------------------------------------------------------------------------------------------
# precision and threads
# ----------------------------------------------------------------------------------------------
def cpu_has_bf16() -> bool:
    """True when this CPU multiplies bf16 natively (AMX tiles or AVX512-BF16): the flags of
    /proc/cpuinfo (Linux), else oneDNN's own check (``hybridrl.sysinfo.cpu_info``'s
    ``bf16_fast``)."""
    return cpu_info()["bf16_fast"]


def resolve_precision(precision: str, device: torch.device) -> str:
    """``fit.precision`` -> ``"bf16"`` or ``"fp32"`` on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"fit.precision={precision!r}; allowed: {PRECISIONS}")
    if precision == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
        return "bf16" if cpu_has_bf16() else "fp32"
    return precision


def autocast(precision: str, device: torch.device):
    """The forward/backward context of a fit at ``precision`` (``"bf16"`` | ``"fp32"``)."""
    if precision == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return nullcontext()


@contextmanager
def fit_threads(threads):
    """Run the block with ``threads`` torch intra-op threads (None: ``os.cpu_count()``)."""
    old = torch.get_num_threads()
    n = int(threads) if threads else (os.cpu_count() or 1)
    if n < 1:
        raise ValueError(f"fit.threads={threads!r} must be >= 1 or null (every core)")
    torch.set_num_threads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(old)


def train_step(actor: StudentActor, opt: torch.optim.Optimizer, obs: torch.Tensor,
               target: torch.Tensor, w: torch.Tensor, precision: str,
               device: torch.device) -> torch.Tensor:
    """One Adam step on the weighted MSE of tanh(mu) (obs [B, D], target [B, 2N], w [B]);
    the loss is reduced in fp32 whatever the autocast precision.  -> loss (detached)."""
    with autocast(precision, device):
        pred = actor(obs)
    loss = (((pred.float() - target) ** 2).mean(-1) * w).sum() / w.sum()
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.detach()


# ----------------------------------------------------------------------------------------------
# tube augmentation
# ----------------------------------------------------------------------------------------------
TUBE_SIGMA = (0.02, 0.2, 0.002, 0.02)  # per segment: theta (rad), theta' (rad/s), L (m), L' (m/s)


class Tube:
    """Perturbed neighbours of labelled states, labelled by the first-order model of the
    teacher (see the module docstring).

    params: the arm; obs [M, D] with the goal env's default layout [x_slow (4N), p_ee, p_goal,
    ...]; target [M, 2N]; jac [M, 2N * 4N] (``schema.LABEL_JAC``); radius r; clip: the targets'
    clip.  ``sample(idx, generator) -> (obs [B, D], target [B, 2N])``.
    """

    def __init__(self, params, obs, target, jac, radius: float, clip: float):
        n = params.n
        if jac.shape[-1] != 8 * n * n:
            raise ValueError(f"label_jac has width {jac.shape[-1]}, expected 8N^2 = {8 * n * n}")
        if obs.shape[-1] < 4 * n + 6:
            raise ValueError("fit.tube_radius needs the [x_slow, p_ee, p_goal] observation "
                             f"layout (obs width {obs.shape[-1]} < 4N + 6)")
        self.p, self.n, self.obs, self.target = params, n, obs, target
        self.layout = ObsLayout(n)  # the default layout's x_slow and p_ee blocks
        self.jac = jac.view(-1, 2 * n, 4 * n)
        self.clip = float(clip)
        self.sigma = float(radius) * torch.tensor(TUBE_SIGMA * n, dtype=torch.float32,
                                                  device=obs.device)

    def sample(self, idx: torch.Tensor, generator: torch.Generator | None = None):
        from ..plant.kinematics import forward_kinematics

        n = self.n
        lay = self.layout
        o = self.obs[idx].clone()
        dx = torch.randn(len(idx), 4 * n, generator=generator).to(o.device) * self.sigma
        o[:, lay.x_slow] += dx
        q = o[:, lay.x_slow][:, lay.x_slow_q]  # [theta_i, L_i] (q order)
        o[:, lay.p_ee] = forward_kinematics(self.p, q.double()).to(o.dtype)
        t = self.target[idx] + torch.einsum("bij,bj->bi", self.jac[idx], dx)
        return o, t.clamp(-self.clip, self.clip)


# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------
def split_by_episode(data: TensorDict, val_frac: float, seed: int):
    """-> (train_idx, val_idx) LongTensors; whole episodes go to one side (by a seeded draw on
    the (round, episode) pair)."""
    ep = data.get(S.EPISODE).squeeze(-1) + 1_000_003 * data.get(S.ROUND).squeeze(-1)
    uniq, inv = torch.unique(ep, return_inverse=True)
    g = torch.Generator().manual_seed(int(seed))
    is_val = torch.rand(len(uniq), generator=g) < val_frac
    if val_frac > 0 and not is_val.any() and len(uniq) > 1:
        is_val[0] = True
    v = is_val[inv]
    return (~v).nonzero().flatten(), v.nonzero().flatten()


def hold_weights(data: TensorDict, w_h: float, tol: float = 0.010) -> torch.Tensor:
    """Per-sample weight [M]: sample_weight x (1 + w_h on samples already inside ``tol``)."""
    d = (data.get(S.ACHIEVED) - data.get(S.DESIRED)).norm(dim=-1)
    w = data.get(S.WEIGHT).squeeze(-1).float()
    return w * (1.0 + float(w_h) * (d < tol).float())


def new_student(cfg, obs_dim: int, n: int) -> StudentActor:
    """A fresh student of ``cfg.student``'s architecture."""
    s = train_config(cfg).student
    return StudentActor(obs_dim, n, list(s.widths), s.encode, s.activation, s.goal_error)


@torch.no_grad()
def warm_start_from(actor: StudentActor, prev: StudentActor, obs: torch.Tensor) -> None:
    """Copy ``prev``'s weights into ``actor`` (same architecture), set ``actor``'s input
    normalization on ``obs`` [M, D] and fold the change into the first layer, so that ``actor``
    computes exactly ``prev``'s function: with z = (e - m) / s, W z + b = W' z' + b' for
    z' = (e - m') / s', W' = W s' / s (per input column) and b' = b + W (m' - m) / s."""
    if (prev.widths, prev.encode, prev.activation, prev.goal_error, prev.obs_dim) != \
            (actor.widths, actor.encode, actor.activation, actor.goal_error, actor.obs_dim):
        raise ValueError("fit.warm_start needs the previous round's student to have the same "
                         f"architecture (widths {prev.widths} vs {actor.widths})")
    actor.load_state_dict(prev.state_dict())
    m, s = prev.obs_mean.clone(), prev.obs_std.clone()
    actor.set_normalization(obs)
    m2, s2 = actor.obs_mean, actor.obs_std
    first = actor.trunk[0]
    W = first.weight.clone()
    first.weight.copy_(W * (s2 / s))
    first.bias.add_(W @ ((m2 - m) / s))


# ----------------------------------------------------------------------------------------------
# the fit
# ----------------------------------------------------------------------------------------------
def fit_student(ctx, cfg, data: TensorDict, tag: str, seed: int,
                select_fn: Callable | None = None,
                init: StudentActor | None = None) -> tuple[StudentActor, dict]:
    """Fit the student to ``data``'s teacher actions (paper, "Distillation with DAgger").

    Loss: weighted MSE of tanh(mu) against targets clipped to +-``fit.target_clip`` (0.999),
    weights ``hold_weights`` (1 + w_h inside 10 mm).  Adam at ``fit.lr``, batches of
    ``fit.batch_size``, ``fit.epochs`` epochs, ``fit.val_frac`` of the episodes held out.
    ``fit.lr_schedule``: ``"constant"`` (the paper) or ``"cosine"`` (Adam's rate decayed to
    ``fit.lr_min`` over the epochs, per step: the fine last epochs fit the hold-phase actions
    that a constant 1e-3 leaves noisy).  Checkpoint selection ``fit.select``: ``"val_mse"``
    (best validation MSE) or ``"success"`` (settled success of ``select_fn(actor) -> rate``
    every ``fit.select_every`` epochs, ties to the lower validation MSE), or ``"last"``.
    ``init``: start from this student's weights (``warm_start_from``) instead of a fresh
    initialization.  ``fit.precision`` / ``fit.threads``: see the module docstring.
    Resumable per epoch: the fit's state is written atomically to ``run_dir/fits/<tag>.state``
    after every epoch (tensors, numbers and strings only: read back with
    ``weights_only=True``).  ``fit.device``: ``auto`` (a CUDA GPU when present, else the CPU),
    ``cpu`` or ``cuda``; the returned actor is on the CPU, in fp32.
    Returns (best actor, info with val_mse, action_rms, epochs, best_epoch, precision,
    samples_per_s).
    """
    cfg = train_config(cfg)  # the schema checked every value (and pipeline.validate the device)
    f = cfg.fit
    epochs, bs, lr = int(f.epochs), int(f.batch_size), float(f.lr)
    clip, w_h, select = float(f.target_clip), float(f.w_h), f.select
    sched_kind = f.lr_schedule
    if select == "success" and select_fn is None:
        raise ValueError("fit.select='success' needs held-out rollouts (select_fn)")
    dev = f.device
    if dev == "cuda" and not torch.cuda.is_available():
        raise ValueError("fit.device='cuda' but no CUDA device is available (use 'auto' or 'cpu')")
    device = torch.device("cuda" if dev == "cuda" or (dev == "auto" and torch.cuda.is_available())
                          else "cpu")
    precision = resolve_precision(f.precision, device)
    with fit_threads(f.threads) as threads:
        actor, info = _fit(ctx, cfg, data, tag, seed, select_fn, init, device, precision,
                           epochs, bs, lr, clip, w_h, select, sched_kind)
    info["threads"] = threads
    return actor, info


def _fit(ctx, cfg, data, tag, seed, select_fn, init, device, precision, epochs, bs, lr, clip,
         w_h, select, sched_kind):
    f = cfg.fit
    obs = data.get(S.OBS).float().to(device)
    target = data.get(S.TEACHER_ACTION).float().clamp(-clip, clip).to(device)
    weight = hold_weights(data, w_h).to(device)
    tr, va = split_by_episode(data, float(f.val_frac), seed)
    if len(tr) == 0:
        raise ValueError(f"fit {tag}: no training samples (dataset of {len(obs)} transitions)")
    radius = float(f.tube_radius)
    tube = None
    if radius > 0:
        if S.LABEL_JAC not in data.keys():
            raise ValueError(f"fit.tube_radius={radius} needs labels with Jacobians "
                             "(algo.label_jacobian=true; the dataset has no 'label_jac')")
        tube = Tube(ctx.params, obs, target, data.get(S.LABEL_JAC).float().to(device), radius,
                    clip)
        w_tube = float(f.tube_weight)
    state_path = Path(ctx.run_dir) / "fits" / f"{tag}.state"
    torch.manual_seed(int(seed))
    actor = new_student(cfg, obs.shape[-1], ctx.params.n)
    tr, va = tr.to(device), va.to(device)
    if init is not None:
        warm_start_from(actor, init.to("cpu"), obs[tr].cpu())
    else:
        actor.set_normalization(obs[tr].cpu())
    actor.to(device)
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    steps_per_epoch = max(1, math.ceil(len(tr) / bs))
    sched = None
    if sched_kind == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=epochs * steps_per_epoch, eta_min=float(f.lr_min))
    run_state = RunState(state_path, actor=actor, opt=opt, sched=sched)
    st, _ = run_state.load({"epoch": 0, "best": None, "best_score": None, "history": []},
                           ctx.resume)

    def val_metrics(model):
        if len(va) == 0:
            return float("nan"), float("nan")
        with torch.no_grad():
            pred = torch.cat([model(obs[va[i:i + 65536]]) for i in range(0, len(va), 65536)])
            err = (pred - target[va]) ** 2
            wv = weight[va]
            mse_w = float((err.mean(-1) * wv).sum() / wv.sum())
            rms = float(err.mean().sqrt())
        return mse_w, rms

    bar = ctx.progress(f"fit {tag}", epochs)
    bar.update(st["epoch"])
    t_train, n_train = 0.0, 0
    for ep in range(st["epoch"], epochs):
        g = torch.Generator().manual_seed(derive("fit_epoch", seed, ep))
        perm = tr[torch.randperm(len(tr), generator=g).to(device)]
        actor.train()
        tot = torch.zeros((), device=device)
        t0 = time.perf_counter()
        for i in range(0, len(perm), bs):
            idx = perm[i:i + bs]
            o, t, w = obs[idx], target[idx], weight[idx]
            if tube is not None:
                oa, ta = tube.sample(idx, g)
                o, t, w = torch.cat([o, oa]), torch.cat([t, ta]), torch.cat([w, w_tube * w])
            loss = train_step(actor, opt, o, t, w, precision, device)
            if sched is not None:
                sched.step()
            tot += loss * len(idx)
        t_train += time.perf_counter() - t0
        n_train += len(perm) * (2 if tube is not None else 1)
        actor.eval()
        mse, rms = val_metrics(actor)
        rec = {"epoch": ep + 1, "train_loss": float(tot) / max(len(perm), 1), "val_mse": mse,
               "action_rms": rms, "lr": float(opt.param_groups[0]["lr"])}
        score = None
        if select == "val_mse":
            score = -mse if math.isfinite(mse) else -rec["train_loss"]
        elif select == "success":
            every = int(f.select_every)
            if (ep + 1) % every == 0 or ep + 1 == epochs:
                rate = float(select_fn(actor.to("cpu")))
                actor.to(device)
                rec["select_success"] = rate
                score = rate - 1e-6 * (mse if math.isfinite(mse) else 0.0)
        else:
            score = ep
        if score is not None and (st["best_score"] is None or score > st["best_score"]):
            st["best_score"] = score
            st["best"] = {"epoch": ep + 1, "state_dict": {k: v.detach().cpu().clone() for k, v
                                                          in actor.state_dict().items()},
                          **{k: v for k, v in rec.items() if k != "epoch"}}
        st["history"].append(rec)
        st["epoch"] = ep + 1
        for k, v in rec.items():
            if k != "epoch":
                ctx.log(f"{tag}/{k}", v, ep + 1)
        run_state.save(st)
        bar.update(1)
        bar.set_postfix(val_mse=f"{mse:.4f}")
    bar.close()
    best = new_student(cfg, obs.shape[-1], ctx.params.n)
    sd = st["best"]["state_dict"] if st["best"] else actor.state_dict()
    best.load_state_dict({k: v.cpu() for k, v in sd.items()})
    best.eval()
    info = {"epochs": st["epoch"], "best_epoch": st["best"]["epoch"] if st["best"] else None,
            "val_mse": st["best"].get("val_mse") if st["best"] else None,
            "action_rms": st["best"].get("action_rms") if st["best"] else None,
            "select_success": st["best"].get("select_success") if st["best"] else None,
            "train_samples": int(len(tr)), "val_samples": int(len(va)),
            "precision": precision, "warm_start": init is not None,
            "tube_radius": radius,
            "samples_per_s": n_train / t_train if t_train > 0 else None}
    return best, info
