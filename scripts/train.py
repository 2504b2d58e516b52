"""Train a policy: ``python scripts/train.py algo=dagger`` (Hydra; groups algo/, arm/, task/,
teacher/, profile/ under conf/; e.g. ``teacher=lqr profile=paper run_dir=runs/x resume=true``).

Wires the parts together: validates the config (a bad value fails at start, naming its key),
builds the arm, the task's goal sampler, the teacher (policy and labeller pool), the TensorBoard
writer and the run directory, runs ``hybridrl.algos.ALGOS[algo.name]``, evaluates the result
with the protocol, exports it (TorchScript + ONNX + JSON) and prints one JSON summary last.

Run directory: ``config.yaml`` (resolved), ``tb/`` (TensorBoard events), ``checkpoints/``,
``data/`` (schema datasets), ``export/``, ``summary.json``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

CONF = str(Path(__file__).resolve().parent.parent / "conf")


class ConfigError(ValueError):
    """A config value outside its allowed range (the message names the key)."""


def validate(cfg: dict) -> None:
    """Fail at start on bad configs, naming the key."""
    from hybridrl.algos import ALGOS
    from hybridrl.envs.goals import GOAL_SAMPLERS
    from hybridrl.policy import ENCODINGS

    name = cfg.get("algo", {}).get("name")
    if name not in ALGOS:
        raise ConfigError(f"algo.name={name!r} is not a known algorithm; allowed: {sorted(ALGOS)}")
    n = cfg.get("arm", {}).get("n")
    if not isinstance(n, int) or not 1 <= n <= 5:
        raise ConfigError(f"arm.n={n!r} must be an integer in 1..5")
    t = cfg.get("teacher", {})
    if t.get("name") not in ("mpc", "lqr"):
        raise ConfigError(f"teacher.name={t.get('name')!r}; allowed: 'mpc', 'lqr'")
    sup = list(t.get("supported_n", [1, 2, 3]))
    if n not in sup:
        raise ConfigError(f"arm.n={n} is not supported by teacher {t.get('name')!r} "
                          f"(teacher.supported_n={sup})")
    s = cfg.get("student", {})
    w = s.get("widths")
    if (not isinstance(w, list) or not 1 <= len(w) <= 8
            or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 8192
                       for v in w)):
        raise ConfigError(f"student.widths={w!r} must be a list of 1..8 integers in [1, 8192]")
    if s.get("encode", "none") not in ENCODINGS:
        raise ConfigError(f"student.encode={s.get('encode')!r}; allowed: {ENCODINGS}")
    if s.get("encode") == "sincos" and cfg.get("env", {}).get("obs_sincos"):
        raise ConfigError("student.encode=sincos with env.obs_sincos=true would encode twice")
    if s.get("goal_error") and cfg.get("env", {}).get("obs_sincos"):
        raise ConfigError("student.goal_error=true needs the [x_slow, p_ee, p_goal] layout; "
                          "env.obs_sincos=true changes it (use student.encode=sincos)")
    e = cfg.get("env", {})
    for k in ("history", "history_stride"):
        v = e.get(k, 1)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"env.{k}={v!r} must be an integer >= 1")
    from hybridrl.teachers.perturb import parse_condition

    plants = e.get("train_plants") or ["nominal"]
    if not isinstance(plants, list):
        raise ConfigError(f"env.train_plants={plants!r} must be a list of conditions")
    for c in plants:
        try:
            parse_condition(c)
        except ValueError as err:
            raise ConfigError(f"env.train_plants: {err}") from None
    gr = t.get("gate_radius", 0.03)
    if t.get("estimator") and not (isinstance(gr, (int, float)) and gr > 0):
        raise ConfigError(f"teacher.gate_radius={gr!r} must be a positive number (m)")
    pm = cfg.get("env", {}).get("pressure_model", "dynamic")
    if pm not in ("dynamic", "ideal"):
        raise ConfigError(f"env.pressure_model={pm!r}; allowed: dynamic, ideal")
    sampler = cfg.get("task", {}).get("sampler")
    if sampler not in GOAL_SAMPLERS:
        raise ConfigError(f"task.sampler={sampler!r} is not a goal sampler; allowed: "
                          f"{sorted(GOAL_SAMPLERS)}")
    f = cfg.get("fit", {})
    if f.get("select") not in ("val_mse", "success", "last"):
        raise ConfigError(f"fit.select={f.get('select')!r}; allowed: val_mse, success, last")
    if f.get("lr_schedule", "constant") not in ("constant", "cosine"):
        raise ConfigError(f"fit.lr_schedule={f.get('lr_schedule')!r}; allowed: constant, cosine")
    if f.get("precision", "auto") not in ("auto", "bf16", "fp32"):
        raise ConfigError(f"fit.precision={f.get('precision')!r}; allowed: auto, bf16, fp32")
    ft = f.get("threads")
    if ft is not None and (isinstance(ft, bool) or not isinstance(ft, int) or ft < 1):
        raise ConfigError(f"fit.threads={ft!r} must be a positive integer or null (every core)")
    for k in ("tube_radius", "tube_weight"):
        v = f.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 10:
            raise ConfigError(f"fit.{k}={v!r} must be a number in [0, 10]")
    if f.get("tube_radius", 0) and not cfg.get("algo", {}).get("label_jacobian", False):
        raise ConfigError(f"fit.tube_radius={f['tube_radius']} needs algo.label_jacobian=true "
                          "(labels with their Jacobians)")
    ik = t.get("ik_starts")
    if ik is not None and ik not in ("home", "yaw"):
        raise ConfigError(f"teacher.ik_starts={ik!r}; allowed: home, yaw, null")
    if not 0 <= float(f.get("val_frac", 0)) < 1:
        raise ConfigError(f"fit.val_frac={f.get('val_frac')!r} must be in [0, 1)")
    for k in ("epochs", "batch_size"):
        if not isinstance(f.get(k), int) or f[k] < 1:
            raise ConfigError(f"fit.{k}={f.get(k)!r} must be a positive integer")
    dl = cfg.get("algo", {}).get("demo_labels", "relabel")
    if dl not in ("executed", "relabel", "fresh"):
        raise ConfigError(f"algo.demo_labels={dl!r}; allowed: executed, relabel, fresh")
    dn = cfg.get("algo", {}).get("demo_noise", 0.0) or 0.0
    if isinstance(dn, bool) or not isinstance(dn, (int, float)) or not 0 <= dn <= 1:
        raise ConfigError(f"algo.demo_noise={dn!r} must be a number in [0, 1]")
    if dn > 0 and dl != "fresh":
        raise ConfigError(f"algo.demo_noise={dn} needs algo.demo_labels=fresh")
    if dl == "fresh" and t.get("estimator") and name in ("bc", "dagger") \
            and not cfg.get("algo", {}).get("dataset_in"):
        raise ConfigError("algo.demo_labels=fresh does not support teacher.estimator=true (its "
                          "labels need the estimate of a closed-loop trajectory): set "
                          "algo.demo_labels=relabel algo.demo_noise=0")
    dms = cfg.get("budget", {}).get("demo_max_steps")
    if dms is not None and (isinstance(dms, bool) or not isinstance(dms, int) or dms < 1):
        raise ConfigError(f"budget.demo_max_steps={dms!r} must be a positive integer or null")
    lb = cfg.get("labeller", {}).get("backend")
    if lb not in ("serial", "local", "ray"):
        raise ConfigError(f"labeller.backend={lb!r}; allowed: serial, local, ray")
    b = cfg.get("budget", {})
    for k in ("demo_episodes", "dagger_episodes", "eval_episodes", "round_eval_episodes",
              "rollout_batch"):
        if not isinstance(b.get(k), int) or b[k] < 1:
            raise ConfigError(f"budget.{k}={b.get(k)!r} must be a positive integer")
    if not isinstance(b.get("dagger_rounds"), int) or b["dagger_rounds"] < 0:
        raise ConfigError(f"budget.dagger_rounds={b.get('dagger_rounds')!r} must be >= 0")
    if cfg.get("resume") and not cfg.get("run_dir"):
        raise ConfigError("resume=true needs run_dir=<the run to continue>")


def _progress(enabled: bool):
    from tqdm import tqdm

    def make(desc, total):
        return tqdm(desc=desc, total=total, leave=False, dynamic_ncols=True, file=sys.stderr,
                    disable=not enabled)
    return make


def build_context(cfg: dict, run_dir: Path, teacher_api=None):
    """The algorithm's ``Context``.  teacher_api: a module-like object with
    ``make_teacher_policy`` and ``TeacherFactory`` (default ``hybridrl.teachers.goal_teacher``)."""
    from torch.utils.tensorboard import SummaryWriter

    from hybridrl.algos.common import Context
    from hybridrl.envs.goals import GOAL_SAMPLERS
    from hybridrl.plant.params import presets
    from hybridrl.teachers.labeller import Labeller
    from hybridrl.teachers.perturb import plant_for

    if teacher_api is None:
        from hybridrl.teachers import goal_teacher as teacher_api
    params = presets(int(cfg["arm"]["n"]))
    task = cfg["task"]["name"]
    tcfg = {k: v for k, v in cfg["teacher"].items() if k != "supported_n" and v is not None}
    if not tcfg.get("canon"):
        tcfg["canon"] = "pressure_aware" if task == "widened" else "first"
    factory = teacher_api.TeacherFactory(params.to_dict(), tcfg)
    lab = cfg["labeller"]
    labeller = Labeller(factory, backend=lab["backend"], workers=lab.get("workers"),
                        chunk_size=int(lab.get("chunk_size", 256)))
    ctx = Context(
        run_dir=run_dir, params=params,
        make_teacher=lambda: teacher_api.make_teacher_policy(params, tcfg, task),
        factory=factory, labeller=labeller,
        goal_sampler=GOAL_SAMPLERS[cfg["task"]["sampler"]](params),
        writer=SummaryWriter(str(run_dir / "tb")),
        env_kwargs={"obs_pressure": bool(cfg["env"]["obs_pressure"]),
                    "obs_sincos": bool(cfg["env"]["obs_sincos"]),
                    "pressure_model": cfg["env"].get("pressure_model", "dynamic"),
                    "history": int(cfg["env"].get("history", 1)),
                    "history_stride": int(cfg["env"].get("history_stride", 1)),
                    "history_actions": bool(cfg["env"].get("history_actions", True))},
        plants=[(c, plant_for(params, c)) for c in (cfg["env"].get("train_plants")
                                                    or ["nominal"])],
        estimator=({"gate_radius": float(tcfg.get("gate_radius", 0.03))}
                   if tcfg.get("estimator") else None),
        max_steps=int(cfg["env"].get("max_steps", 500)),
        resume=bool(cfg.get("resume", False)), progress=_progress(bool(cfg.get("progress", True))),
        seed=int(cfg["seed"]))
    return ctx


def run_pipeline(cfg: dict, run_dir: str | Path, teacher_api=None) -> dict:
    """Validate, train, evaluate, export.  Returns the summary (also written to
    ``run_dir/summary.json``)."""
    import torch

    from hybridrl.algos import ALGOS
    from hybridrl.algos.common import export_student, final_evaluation, write_json
    from hybridrl.policy import config_hash

    validate(cfg)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    saved = run_dir / "config.yaml"
    if cfg.get("resume") and saved.exists():
        old = OmegaConf.to_container(OmegaConf.load(saved))
        diff = sorted(k for k in set(old) | set(cfg) if k not in ("resume", "run_dir", "progress")
                      and old.get(k) != cfg.get(k))
        if diff:
            raise ConfigError(f"resume=true with a config that differs from the run's in {diff}")
    OmegaConf.save(OmegaConf.create(cfg), saved)
    t0 = time.perf_counter()
    ctx = build_context(cfg, run_dir, teacher_api)
    try:
        out = ALGOS[cfg["algo"]["name"]](cfg, ctx)
        actor = out.pop("actor")
        t_train = time.perf_counter() - t0
        summary = {"algo": cfg["algo"]["name"], "arm": cfg["arm"]["n"], "task": cfg["task"]["name"],
                   "teacher": cfg["teacher"]["name"], "profile": cfg["budget"].get("name"),
                   "seed": cfg["seed"], "config_hash": config_hash(cfg), "run_dir": str(run_dir),
                   "train_seconds": t_train, **out}
        if out.get("policy_wrapper") == "joint":
            summary["evaluation_note"] = ("joint-space goals: the student's input is not the "
                                          "env observation; see joint_goal_eval")
        elif cfg["eval"].get("final", True):
            summary["evaluation"] = final_evaluation(ctx, cfg, actor)
            for k, v in summary["evaluation"].items():
                ctx.log(f"final/{k}_success", v["success"]["rate"], 0)
                ctx.log(f"final/{k}_collision", v["collision"]["rate"], 0)
        if cfg["eval"].get("export", True):
            extra = {"summary_success": _headline(summary)}
            if out.get("policy_wrapper") == "joint":
                extra.update(obs_dim=actor.obs_dim, goal_space="joint",
                             input_layout="[observation without its p_goal block, q_goal [2N]]")
            summary["export"] = export_student(ctx, cfg, actor, extra)
        summary["wall_seconds"] = time.perf_counter() - t0
        summary = _finite(summary)
        write_json(run_dir / "summary.json", summary)
    finally:
        ctx.writer.flush()
        ctx.writer.close()
        ctx.labeller.close()
    return summary


def _finite(o):
    """JSON-safe copy: non-finite floats become null (strict JSON has no NaN)."""
    if isinstance(o, float):
        return o if o == o and abs(o) != float("inf") else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def _headline(summary):
    ev = summary.get("evaluation") or {}
    return {k: v["success"]["rate"] for k, v in ev.items()}


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(dcfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    cfg = OmegaConf.to_container(dcfg, resolve=True)
    run_dir = cfg.get("run_dir") or HydraConfig.get().runtime.output_dir
    cfg["run_dir"] = str(run_dir)
    try:
        summary = run_pipeline(cfg, run_dir)
    except ConfigError as e:
        print(f"config error: {e}", file=sys.stderr)
        sys.exit(2)
    print(human_summary(summary))
    print(json.dumps(summary, default=str, allow_nan=False))


def human_summary(summary: dict) -> str:
    """A few lines for a person: success per evaluation (pooled over seeds, Wilson 95 %
    interval), collisions, wall time and where the export is."""
    from hybridrl.eval.metrics import rate

    ev = summary.get("evaluation") or {}
    lines = [f"{summary.get('algo')} at N = {summary.get('arm')}, task {summary.get('task')}, "
             f"profile {summary.get('profile')}, seed {summary.get('seed')}"]
    for who in ("student", "teacher"):
        rows = {k: v for k, v in ev.items() if k.startswith(who + "_")}
        if not rows:
            continue
        k = sum(v["success"]["k"] for v in rows.values())
        n = sum(v["success"]["n"] for v in rows.values())
        kc = sum(v["collision"]["k"] for v in rows.values())
        r = rate(k, n)
        seeds = ", ".join(f"{name.split('seed')[-1]}: {100 * v['success']['rate']:.1f} %"
                          for name, v in rows.items())
        lines.append(f"  {who:8s} settled {100 * r['rate']:.1f} % [{100 * r['low']:.1f}, "
                     f"{100 * r['high']:.1f}] on {n} goals ({seeds}); collisions {kc} of {n}")
    w = summary.get("wall_seconds")
    if w is not None:
        lines.append(f"  wall time {int(w // 60)} min {int(w % 60)} s")
    ex = summary.get("export") or {}
    if ex.get("onnx"):
        lines.append(f"  export: {ex.get('onnx')} (and {ex.get('pt')}, {ex.get('json')})")
    lines.append(f"  run directory: {summary.get('run_dir')}")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
