"""The training pipeline as a library: config -> arm, teacher, labeller pool, run directory,
algorithm, evaluation, export, in one place that ``scripts/train.py``, the experiment scripts
and :func:`train` (``hybridrl.train``) share.

    >>> import hybridrl
    >>> run = hybridrl.train(["algo=bc", "teacher=lqr", "budget.demo_episodes=4"],
    ...                      run_dir="runs/tiny")                       # doctest: +SKIP
    >>> run.success                       # settled success per evaluation  # doctest: +SKIP
    >>> hybridrl.evaluate(run.export["onnx"], episodes=20, seed=1000)   # doctest: +SKIP

``train(overrides)`` composes ``overrides`` (Hydra's ``key=value`` grammar, the groups of
``conf/``) and checks them with the schema and the cross-field rules (:func:`validate`) before
any work: bad input raises :class:`hybridrl.config.ConfigError` naming the key.

Run directory: ``config.yaml`` (resolved; absolute paths written relative to the repository,
:func:`portable_config`), ``tb/`` (TensorBoard events), ``checkpoints/``, ``data/`` (schema
datasets), ``export/``, ``summary.json``.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from hybridrl.config import CONF, ConfigError, check_train, compose, train_config

# the checkout (portable_config's paths are relative to it); for an installed (non-editable)
# package, whose parent is site-packages, the working directory instead
_HERE = Path(__file__).resolve().parent.parent
ROOT = _HERE if (_HERE / "pyproject.toml").is_file() else Path.cwd()


def validate(cfg: dict) -> None:
    """Fail at start on a bad config, naming the key: every key, its type and its range by the
    schema (``hybridrl.config``), then the rules that tie keys together and to this machine."""
    check_train(cfg)
    a, e, f, s, t = (cfg[k] for k in ("algo", "env", "fit", "student", "teacher"))
    n = cfg["arm"]["n"]
    if n not in t["supported_n"]:
        raise ConfigError(f"arm.n={n} is not supported by teacher {t['name']!r} "
                          f"(teacher.supported_n={t['supported_n']})")
    if s["encode"] == "sincos" and e["obs_sincos"]:
        raise ConfigError("student.encode=sincos with env.obs_sincos=true would encode twice")
    if s["goal_error"] and e["obs_sincos"]:
        raise ConfigError("student.goal_error=true needs the [x_slow, p_ee, p_goal] layout; "
                          "env.obs_sincos=true changes it (use student.encode=sincos)")
    jac = a.get("label_jacobian", False)  # a key of BC's and DAgger's schema only
    if f["tube_radius"] and not jac:
        raise ConfigError(f"fit.tube_radius={f['tube_radius']} needs algo.label_jacobian=true "
                          "(labels with their Jacobians)")
    dl, dn = a.get("demo_labels"), a.get("demo_noise") or 0.0
    if jac and dl == "executed":
        raise ConfigError("algo.label_jacobian=true needs fresh labels (algo.demo_labels=fresh "
                          "or relabel), not the executed commands")
    if dn > 0 and dl != "fresh":
        raise ConfigError(f"algo.demo_noise={dn} needs algo.demo_labels=fresh")
    if dl == "fresh" and t["estimator"] and a["name"] in ("bc", "dagger") \
            and not a.get("dataset_in"):
        raise ConfigError("algo.demo_labels=fresh does not support teacher.estimator=true (its "
                          "labels need the estimate of a closed-loop trajectory): set "
                          "algo.demo_labels=relabel algo.demo_noise=0")
    if cfg["resume"] and not cfg["run_dir"]:
        raise ConfigError("resume=true needs run_dir=<the run to continue>")
    if f["device"] == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError("fit.device=cuda but no CUDA device is available; allowed here: "
                              "auto, cpu")
    if cfg["labeller"]["backend"] == "ray" and importlib.util.find_spec("ray") is None:
        raise ConfigError("labeller.backend=ray needs Ray (pip install 'hybridrl[ray]'); "
                          "allowed here: serial, local")


def portable_config(cfg, root: str | Path = ROOT):
    """``cfg`` as ``run_dir/config.yaml`` keeps it and as its ``config_hash`` is taken: every
    absolute path (any string value that is one) made relative to the repository root
    (``os.path.relpath``: ``runs/x`` for a run inside the checkout, ``../runs/x`` beside it).
    The file is what is copied beside a committed export (``models/<name>.config.yaml``): it
    names no machine's directory layout, and a run hashes alike wherever the checkout lies.
    Relative paths are kept as given (the commands in the docs run from the repository root)."""
    if isinstance(cfg, dict):
        return {k: portable_config(v, root) for k, v in cfg.items()}
    if isinstance(cfg, (list, tuple)):
        return [portable_config(v, root) for v in cfg]
    if isinstance(cfg, str) and os.path.isabs(cfg):
        return os.path.relpath(cfg, root)
    return cfg


def _progress(enabled: bool):
    from tqdm import tqdm

    def make(desc, total):
        return tqdm(desc=desc, total=total, leave=False, dynamic_ncols=True, file=sys.stderr,
                    disable=not enabled)
    return make


def build_context(cfg, run_dir: Path, teacher_api=None):
    """The algorithm's ``Context`` of the config ``cfg`` (typed, or a resolved mapping: see
    ``hybridrl.config.train_config``).  teacher_api: a module-like object with
    ``make_teacher_policy`` and ``TeacherFactory`` (default ``hybridrl.teachers.goal_teacher``)."""
    import dataclasses

    from torch.utils.tensorboard import SummaryWriter

    from hybridrl.algos.common import Context
    from hybridrl.envs.goals import GOAL_SAMPLERS
    from hybridrl.plant.params import presets
    from hybridrl.teachers.labeller import Labeller
    from hybridrl.teachers.goal_teacher import default_canon
    from hybridrl.teachers.perturb import plant_for

    if teacher_api is None:
        from hybridrl.teachers import goal_teacher as teacher_api
    cfg = train_config(cfg)
    params = presets(int(cfg.arm.n))
    task = cfg.task.name
    # canon null: chosen by task, here, so that the labeller's workers canonicalize alike
    tcfg = dataclasses.replace(cfg.teacher, canon=cfg.teacher.canon or default_canon(task))
    factory = teacher_api.TeacherFactory(params.to_dict(), tcfg)
    lab = cfg.labeller
    labeller = Labeller(factory, backend=lab.backend, workers=lab.workers,
                        chunk_size=int(lab.chunk_size))
    e = cfg.env
    ctx = Context(
        run_dir=run_dir, params=params,
        make_teacher=lambda: teacher_api.make_teacher_policy(params, tcfg, task),
        factory=factory, labeller=labeller,
        goal_sampler=GOAL_SAMPLERS[cfg.task.sampler](params),
        writer=SummaryWriter(str(run_dir / "tb")),
        env_kwargs={"obs_pressure": e.obs_pressure, "obs_sincos": e.obs_sincos,
                    "pressure_model": e.pressure_model, "history": int(e.history),
                    "history_stride": int(e.history_stride),
                    "history_actions": e.history_actions, "compile_plant": e.compile_plant},
        plants=[(c, plant_for(params, c)) for c in (e.train_plants or ["nominal"])],
        estimator=({"gate_radius": float(tcfg.gate_radius)} if tcfg.estimator else None),
        max_steps=int(e.max_steps), resume=cfg.resume, progress=_progress(cfg.progress),
        seed=int(cfg.seed))
    return ctx


# keys a resumed run may change: the frame budget of SAC + HER / fine-tuning (a stream run
# continues from its last checkpoint to the new budget)
EXTENDABLE = (("budget", "sac_frames"), ("algo", "frames"))


def run_pipeline(cfg: dict, run_dir: str | Path, teacher_api=None) -> dict:
    """Validate, train, evaluate, export.  Returns the summary (also written to
    ``run_dir/summary.json``)."""
    import torch

    from hybridrl.algos import ALGOS
    from hybridrl.algos.common import export_student, final_evaluation, write_json
    from hybridrl.algos.runfiles import json_safe
    from hybridrl.policy import config_hash
    from hybridrl.sysinfo import cpu_info

    validate(cfg)
    if cfg.get("threads"):
        torch.set_num_threads(int(cfg["threads"]))
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    saved = run_dir / "config.yaml"
    kept = portable_config(cfg)  # what the file holds and the hash is taken of
    if cfg.get("resume") and saved.exists():
        old = portable_config(OmegaConf.to_container(OmegaConf.load(saved)))

        def comparable(c):  # a run may be extended: its frame budget may change on resume
            c = {k: (dict(v) if isinstance(v, dict) else v) for k, v in c.items()}
            for grp, key in EXTENDABLE:
                if isinstance(c.get(grp), dict):
                    c[grp].pop(key, None)
            return c

        old_c, new_c = comparable(old), comparable(kept)
        diff = sorted(k for k in set(old_c) | set(new_c)
                      if k not in ("resume", "run_dir", "progress") and old_c.get(k) != new_c.get(k))
        if diff:
            keys = []
            for k in diff:  # name the keys inside a group, with both values
                o, n = old_c.get(k), new_c.get(k)
                if isinstance(o, dict) and isinstance(n, dict):
                    keys += [f"{k}.{j} (run: {o.get(j)!r}, now: {n.get(j)!r})"
                             for j in sorted(set(o) | set(n)) if o.get(j) != n.get(j)]
                else:
                    keys.append(f"{k} (run: {o!r}, now: {n!r})")
            raise ConfigError("resume=true with a config that differs from the run's: "
                              + ", ".join(keys))
    OmegaConf.save(OmegaConf.create(kept), saved)
    t0 = time.perf_counter()
    ctx = build_context(cfg, run_dir, teacher_api)
    try:
        out = ALGOS[cfg["algo"]["name"]](train_config(cfg), ctx)
        actor = out.pop("actor")
        t_train = time.perf_counter() - t0
        summary = {"algo": cfg["algo"]["name"], "arm": cfg["arm"]["n"], "task": cfg["task"]["name"],
                   "teacher": cfg["teacher"]["name"], "profile": cfg["budget"]["name"],
                   "seed": cfg["seed"], "config_hash": config_hash(kept), "run_dir": str(run_dir),
                   "train_seconds": t_train, "cpu": cpu_info(), **out}
        if out.get("policy_wrapper") == "joint":
            summary["evaluation_note"] = ("joint-space goals: the student's input is not the "
                                          "env observation; see joint_goal_eval")
        elif cfg["eval"]["final"]:
            summary["evaluation"] = final_evaluation(ctx, cfg, actor)
            for k, v in summary["evaluation"].items():
                ctx.log(f"final/{k}_success", v["success"]["rate"], 0)
                ctx.log(f"final/{k}_collision", v["collision"]["rate"], 0)
        if cfg["eval"]["export"]:
            extra = {"summary_success": _headline(summary)}
            if out.get("policy_wrapper") == "joint":
                extra.update(obs_dim=actor.obs_dim, goal_space="joint",
                             input_layout="[observation without its p_goal block, q_goal [2N]]")
            summary["export"] = export_student(ctx, kept, actor, extra)
        summary["wall_seconds"] = time.perf_counter() - t0
        summary = json_safe(summary)
        write_json(run_dir / "summary.json", summary)
    finally:
        ctx.writer.flush()
        ctx.writer.close()
        ctx.labeller.close()
    return summary


def _headline(summary):
    ev = summary.get("evaluation") or {}
    return {k: v["success"]["rate"] for k, v in ev.items()}


@dataclass(frozen=True)
class RunResult:
    """What :func:`train` returns: the run's summary (as ``run_dir/summary.json`` holds it)."""

    summary: dict
    run_dir: Path

    @property
    def export(self) -> dict | None:
        """Paths of the exported student (``onnx``, ``pt2``, ``json``), or None."""
        return self.summary.get("export")

    @property
    def success(self) -> dict:
        """Settled success rate per final evaluation, e.g. ``{"student_seed1000": 0.95}``."""
        return _headline(self.summary)


def config(overrides=()) -> dict:
    """The checked config of ``overrides`` (``key=value`` strings, as on train.py's command
    line): composed from ``conf/``, checked by the schema and :func:`validate`.  Bad input
    raises :class:`ConfigError` naming the key."""
    cfg = compose(CONF, list(overrides))
    validate(cfg)
    return cfg


def train(overrides=(), run_dir: str | Path | None = None, teacher_api=None) -> RunResult:
    """Train, evaluate and export as ``python scripts/train.py *overrides`` does, from Python.

    overrides: ``key=value`` strings (``["algo=dagger", "arm=n3", "seed=1"]``); run_dir: the run
    directory (default: ``run_dir=`` among the overrides, else
    ``outputs/<algo>/<date>_<time>`` under the working directory, as Hydra names it).  Bad input
    raises :class:`ConfigError` before any work; a KeyboardInterrupt closes the labeller pool
    and propagates (the run continues with ``resume=true``)."""
    cfg = config(overrides)
    run_dir = Path(run_dir or cfg.get("run_dir")
                   or Path("outputs") / cfg["algo"]["name"] / time.strftime("%Y-%m-%d_%H-%M-%S"))
    cfg["run_dir"] = str(run_dir)
    return RunResult(run_pipeline(cfg, run_dir, teacher_api), run_dir)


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
        cpu = summary.get("cpu") or {}
        on = f" on {cpu.get('model')}, {cpu.get('usable_cpus')} CPUs" if cpu else ""
        lines.append(f"  wall time {int(w // 60)} min {int(w % 60)} s{on}")
    ex = summary.get("export") or {}
    if ex.get("onnx"):
        lines.append(f"  export: {ex.get('onnx')} (and {ex.get('pt2')}, {ex.get('json')})")
    rd = summary.get("run_dir")
    lines.append(f"  run directory: {rd} (summary.json, config.yaml, export/, checkpoints/, tb/)")
    lines.append("next:")
    if ex.get("onnx"):
        task = summary.get("task")
        lines.append(f"  python scripts/evaluate.py policy={ex['onnx']} "
                     + (f"task={task} " if task and task != "raw" else "")
                     + "episodes=500 seed=1000   # score the export")
    lines.append(f"  tensorboard --logdir {rd}/tb   # the fits' losses, held-out success per round")
    if summary.get("rounds"):
        lines.append(f"  python scripts/experiments/figures.py figure=distill "
                     f"summary={rd}/summary.json out={rd}/figures/distill   # plot the run")
    elif (summary.get("training") or {}).get("curve"):
        lines.append(f"  python scripts/experiments/figures.py figure=rq6 "
                     f"\"runs=['this run={rd}/summary.json']\" out={rd}/figures/curve"
                     "   # plot the learning curve")
    return "\n".join(lines)


