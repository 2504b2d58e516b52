"""The configuration schema: every key of ``conf/**/*.yaml`` (``scripts/train.py``) and of
``scripts/evaluate.py``, with its type and allowed values, checked once at start.

Each config group is a dataclass; a field's type is its annotation (``int``, ``float``, ``bool``,
``str``, ``Optional[...]``, ``list[...]``, ``dict``, ``Any`` or another schema dataclass) and its
allowed values are the field's metadata, written with :func:`key`:

========== ============================================================================
``ge`` ...  bounds ``ge``, ``gt``, ``le``, ``lt`` of a number (of each item of a list of numbers)
``choices`` allowed values: a tuple, or a zero-argument function returning a registry's keys
``length``  ``(min, max)`` items of a list (``max`` None: no upper bound)
``null``    what ``null`` means for an ``Optional`` key (for the message)
``check``   ``value -> None | str``: a value check beyond the above, the text says what is wrong
``allowed`` the text of "expected ..." where the generated one would not say it well
========== ============================================================================

The train schema has no defaults: the YAML files hold every default and document every key
beside it, and a key missing from the YAML is an error like an unknown one.  ``algo`` and
``teacher`` are checked by the schema of their ``name`` (``ALGO_SCHEMAS``, ``TEACHER_SCHEMAS``).

The checker is strict on purpose: an integer key takes an integer (not ``2.0``, not ``true``,
not ``"2"``), a number key a finite int or float, a flag ``true`` / ``false``, a string key a
string.  (OmegaConf's structured merge converts ``5`` to ``"5"``, ``2`` to ``True`` and ``"5"``
to ``5`` silently, so it is not used to check.)  Values pass unchanged: validation never alters
a config.  Every error is a :class:`ConfigError` with a one-line message that names the key
(dotted, e.g. ``fit.lr``), the bad value and what is allowed.  Cross-field rules (a key that is
valid alone but not with another) stay with their script (``scripts/train.py validate``).

Typed: :func:`train_config` instantiates a checked config as these dataclasses (``cfg.fit.lr``,
``cfg.algo`` the dataclass of its name), which is what the algorithms read; a teacher's config
is :func:`teacher_config` (its YAML with overrides).  Dataclasses rather than pydantic models:
the checker above already refuses every coercion pydantic's lax mode would make, its messages
are the project's one-line form naming the key, and the schema stays free of a dependency;
instantiating after the check is all typing needs.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional


class ConfigError(ValueError):
    """A config value outside its allowed range (the one-line message names the key)."""


class BadInput(SystemExit):
    """Exit status 2 for a refused command line; ``str()`` is the one-line message, which the
    script's ``__main__`` prints to stderr (the library never prints)."""

    def __init__(self, message: str):
        super().__init__(2)
        self.message = " ".join(str(message).split("\n"))

    def __str__(self) -> str:
        return self.message


DEBUG_ENV = "HYBRIDRL_DEBUG"


def debug() -> bool:
    """``HYBRIDRL_DEBUG=1``: bad input raises its original exception (with its traceback)."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0", "false")


def parse_keys(argv, schema) -> dict:
    """Flat ``key=value`` arguments (OmegaConf dotlist values) over ``schema``'s defaults ->
    the checked config; ``ConfigError`` naming the argument or key (hybridrl.cli.args.parse:
    every script)."""
    import yaml
    from omegaconf import OmegaConf

    defaults = dataclasses.asdict(schema())
    over = {}
    for a in argv:
        if "=" not in a:
            raise ConfigError(f"argument {a!r} is not key=value; keys: {', '.join(defaults)}")
        try:
            over.update(OmegaConf.to_container(OmegaConf.from_dotlist([a])))
        except yaml.YAMLError as err:
            raise ConfigError(f"cannot parse {a!r}: {str(err).splitlines()[0]}") from None
    cfg = {**defaults, **over}
    check(schema, cfg)
    return cfg


class refuse_bad_input:
    """``with refuse_bad_input("train.py"): ...``: a :class:`ConfigError` inside becomes
    :class:`BadInput` (exit status 2, ``"train.py: error: <message>"``), unless
    ``HYBRIDRL_DEBUG=1``, where it propagates with its traceback."""

    def __init__(self, prog: str):
        self.prog = prog

    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        if kind is not None and issubclass(kind, ConfigError) and not debug():
            raise BadInput(f"{self.prog}: error: {err}") from None
        return False


def key(*, ge=None, gt=None, le=None, lt=None, choices=None, length=None, null=None, check=None,
        allowed=None, default=dataclasses.MISSING):
    """A schema field with its allowed values (see the module docstring)."""
    meta = dict(ge=ge, gt=gt, le=le, lt=lt, choices=choices, length=length, null=null,
                check=check, allowed=allowed)
    return field(default=default, metadata={k: v for k, v in meta.items() if v is not None})


# ---------------------------------------------------------------------------------------------
# registries and value checks (imported lazily: checking a config loads no model code)
# ---------------------------------------------------------------------------------------------
def _goal_samplers():
    from .envs.goals import GOAL_SAMPLERS

    return tuple(sorted(GOAL_SAMPLERS))


def _encodings():
    from .policy import ENCODINGS

    return tuple(ENCODINGS)


def _backends():
    from .teachers.labeller import Labeller

    return tuple(Labeller.BACKENDS)


def _ik_starts():
    from .teachers.goal_teacher import IK_STARTS

    return tuple(IK_STARTS)


def plant_conditions(v) -> str | None:
    """A ``check=``: every item a plant condition (``nominal``, ``massX``, ``payloadX``:
    ``hybridrl.teachers.perturb.parse_condition``); the train schema's ``env.train_plants`` and
    the scripts' condition lists (``hybridrl.cli.args``)."""
    from .teachers.perturb import parse_condition

    for c in v or ():
        try:
            parse_condition(c)
        except ValueError as err:
            return str(err)
    return None


def _existing_path(v) -> str | None:
    if v is not None and not os.path.exists(v):
        return f"no such file or directory {v!r} (null: none)"
    return None


def _fraction_or_list(v) -> str | None:
    vals = v if isinstance(v, list) else [v]
    if isinstance(v, list) and not v:
        return "an empty list (expected a number in [0, 1] or a list of them, one per round)"
    for b in vals:
        if not _is_number(b) or not 0 <= b <= 1:
            return "expected a number in [0, 1] or a list of them, one per round"
    return None


def _region(v) -> str | None:
    if v is None:
        return None
    from .envs.goals import RegionGoalSampler

    allowed = sorted(RegionGoalSampler.KEYS)
    if not isinstance(v, dict):
        return f"expected null or a mapping of {allowed} (m, rad) and combine (any | all)"
    for k, x in v.items():
        if k == "combine":
            if x not in ("any", "all"):
                return f"combine={_show(x)}; allowed: 'any', 'all'"
        elif k not in RegionGoalSampler.KEYS:
            return f"unknown threshold {k!r}; allowed: {allowed} and combine"
        elif not _is_number(x):
            return f"{k}={_show(x)} must be a number (m for reach, rad for bend and yaw)"
    if not set(v) - {"combine"}:
        return f"no threshold; give at least one of {allowed}"
    return None


# ---------------------------------------------------------------------------------------------
# the train schema (conf/)
# ---------------------------------------------------------------------------------------------
WIDTHS = dict(length=(1, 8), ge=1, le=8192)
DEMO_KEEP = ("settled", "all")
GAMMA, TAU = dict(ge=0.0, lt=1.0), dict(gt=0.0, le=1.0)


@dataclass
class ArmConfig:
    n: int = key(ge=1, le=5)


@dataclass
class StudentConfig:
    widths: list[int] = key(**WIDTHS)
    encode: str = key(choices=_encodings)
    activation: str = key(choices=("relu", "tanh", "elu"))
    goal_error: bool = key()


@dataclass
class FitConfig:
    lr: float = key(gt=0)
    lr_schedule: str = key(choices=("cosine", "constant"))
    lr_min: float = key(ge=0)
    batch_size: int = key(ge=1)
    epochs: int = key(ge=1)
    target_clip: float = key(gt=0, le=1)
    w_h: float = key(ge=0)
    val_frac: float = key(ge=0, lt=1)
    select: str = key(choices=("last", "val_mse", "success"))
    device: str = key(choices=("auto", "cpu", "cuda"))
    precision: str = key(choices=("auto", "bf16", "fp32"))
    threads: Optional[int] = key(ge=1, null="every core")
    warm_start: bool = key()
    tube_radius: float = key(ge=0, le=10)
    tube_weight: float = key(ge=0, le=10)
    select_every: int = key(ge=1)
    select_episodes: int = key(ge=1)


@dataclass
class EnvConfig:
    obs_pressure: bool = key()
    obs_sincos: bool = key()
    pressure_model: str = key(choices=("dynamic", "ideal"))
    max_steps: int = key(ge=1)
    history: int = key(ge=1)
    history_stride: int = key(ge=1)
    history_actions: bool = key()
    train_plants: list[str] = key(check=plant_conditions)
    compile_plant: bool = key()


@dataclass
class LabellerConfig:
    backend: str = key(choices=_backends)
    workers: Optional[int] = key(ge=1, null="the machine's CPU count")
    chunk_size: int = key(ge=1)


@dataclass
class EvalConfig:
    teacher: bool = key()
    final: bool = key()
    export: bool = key()


@dataclass
class TaskConfig:
    name: str = key(choices=_goal_samplers)
    sampler: str = key(choices=_goal_samplers)


@dataclass
class BudgetConfig:
    name: str = key()
    demo_episodes: int = key(ge=1)
    demo_max_steps: Optional[int] = key(ge=1, null="env.max_steps")
    dagger_rounds: int = key(ge=0)
    dagger_episodes: int = key(ge=1)
    label_stride: int = key(ge=1)
    epochs: int = key(ge=1)
    round_eval_episodes: int = key(ge=1)
    eval_episodes: int = key(ge=1)
    eval_seeds: list[int] = key(length=(1, None), ge=0)
    eval_batch: Optional[int] = key(ge=1, null="all")
    rollout_batch: int = key(ge=1)
    sac_frames: int = key(ge=1)
    td3bc_updates: int = key(ge=1)


@dataclass
class TeacherConfig:
    """conf/teacher/lqr.yaml."""
    name: str = key(choices=("lqr",))
    supported_n: list[int] = key(length=(1, None), ge=1, le=5)
    canon: Optional[str] = key(choices=("first", "pressure_aware"), null="by task")
    ik_starts: Optional[str] = key(choices=_ik_starts, null="the paper's starts")
    ik_accept_tol: float = key(ge=0, lt=0.01)
    estimator: bool = key()
    gate_radius: float = key(gt=0)
    hysteresis_comp: bool = key()


@dataclass
class MPCTeacherConfig(TeacherConfig):
    """conf/teacher/mpc.yaml."""
    name: str = key(choices=("mpc",))
    horizon: int = key(ge=1, le=1000)
    inertia_scaling: bool = key()
    observer: bool = key()
    observer_T: float = key(ge=0.005)
    observer_T_bellows: float = key(ge=0.005)
    observer_channels: str = key(choices=("all", "joints"))


@dataclass
class DemoConfig:
    """The demonstration keys of BC and DAgger (conf/algo/bc.yaml)."""
    name: str = key(choices=("bc",))
    dataset_in: Optional[str] = key(check=_existing_path)
    demo_keep: str = key(choices=DEMO_KEEP)
    demo_labels: str = key(choices=("relabel", "executed", "fresh"))
    label_jacobian: bool = key()
    demo_noise: Optional[float] = key(ge=0, le=1, null="0")


@dataclass
class DaggerConfig(DemoConfig):
    name: str = key(choices=("dagger",))
    rounds: int = key(ge=0)
    label_stride: int = key(ge=1)
    beta: Any = key(check=_fraction_or_list,
                    allowed="a number in [0, 1] or a list of them, one per round")
    stop_on_plateau: bool = key()
    hard_region: Optional[dict] = key(check=_region, null="none")
    hard_region_rounds: Optional[list[int]] = key(ge=0, null="every round")


@dataclass
class OffPolicyConfig:
    """The keys SAC + HER, SAC fine-tuning and TD3+BC share."""
    batch_size: int = key(ge=1)
    lr: float = key(gt=0)
    gamma: float = key(**GAMMA)
    tau: float = key(**TAU)
    critic_widths: list[int] = key(**WIDTHS)
    log_every: int = key(ge=1)


@dataclass
class SACConfig(OffPolicyConfig):
    """The keys SAC + HER and SAC fine-tuning share."""
    frames: int = key(ge=1)
    envs: int = key(ge=1)
    utd: float = key(gt=0)
    alpha_init: float = key(gt=0)
    buffer_size: int = key(ge=1)


@dataclass
class SACStreamConfig(SACConfig):
    """The collection-loop keys SAC + HER and SAC fine-tuning share (``algo.collect=stream``:
    lock-step auto-resetting envs, ``train_stream``)."""
    collect: str = key(choices=("episodes", "stream"))
    updates_per_step: float = key(gt=0)
    precision: str = key(choices=("auto", "bf16", "fp32"))
    flush_every: int = key(ge=1)
    eval_every: int = key(ge=0)
    eval_episodes: int = key(ge=1)
    eval_seed: int = key(ge=0)
    keep_best: bool = key()
    checkpoint_every: int = key(ge=0)


@dataclass
class SACHERConfig(SACStreamConfig):
    name: str = key(choices=("sac_her",))
    init_random_frames: int = key(ge=0)
    her_ratio: float = key(ge=0, le=1)
    her_strategy: str = key(choices=("future", "final", "episode", "random"))
    her_settle: str = key(choices=("exact", "none"))
    obs_norm: str = key(choices=("task", "none"))
    goal_space: str = key(choices=("task", "joint"))


@dataclass
class SACFinetuneConfig(SACStreamConfig):
    name: str = key(choices=("sac_finetune",))
    actor_in: Optional[str] = key(check=_existing_path)
    obs_norm: str = key(choices=("actor", "none"))
    dataset_in: Optional[str] = key(check=_existing_path)
    # the bounds of the actor's clamp (hybridrl.policy.LOG_STD_MIN, LOG_STD_MAX)
    init_log_std: Optional[float] = key(ge=-10.0, le=2.0, null="keep the head as cloned")
    warmup_updates: int = key(ge=0)
    dwell_bonus: float = key(ge=0)
    demo_keep: str = key(choices=DEMO_KEEP)


@dataclass
class TD3BCConfig(OffPolicyConfig):
    name: str = key(choices=("td3bc",))
    dataset_in: Optional[str] = key(check=_existing_path)
    updates: int = key(ge=1)
    alpha: float = key(gt=0)
    policy_noise: float = key(ge=0)
    noise_clip: float = key(ge=0)
    policy_delay: int = key(ge=1)
    bc_target: str = key(choices=("executed", "teacher"))
    demo_keep: str = key(choices=DEMO_KEEP)
    obs_norm: str = key(choices=("actor", "none"))
    eval_every: int = key(ge=0)
    eval_episodes: int = key(ge=1)
    eval_seed: int = key(ge=0)
    precision: str = key(choices=("auto", "bf16", "fp32"))


ALGO_SCHEMAS = {"bc": DemoConfig, "dagger": DaggerConfig, "sac_her": SACHERConfig,
                "sac_finetune": SACFinetuneConfig, "td3bc": TD3BCConfig}
TEACHER_SCHEMAS = {"mpc": MPCTeacherConfig, "lqr": TeacherConfig}


@dataclass
class TrainConfig:
    """conf/config.yaml with its groups, as ``scripts/train.py`` composes and resolves it."""
    seed: int = key(ge=0)
    run_dir: Optional[str] = key(null="Hydra's output directory")
    resume: bool = key()
    progress: bool = key()
    threads: Optional[int] = key(ge=1, null="torch's default")
    student: StudentConfig = key()
    fit: FitConfig = key()
    env: EnvConfig = key()
    labeller: LabellerConfig = key()
    eval: EvalConfig = key()
    # checked by the schema of their name (ALGO_SCHEMAS, TEACHER_SCHEMAS); typed: that dataclass
    algo: typing.Union[DemoConfig, DaggerConfig, SACHERConfig, SACFinetuneConfig,
                       TD3BCConfig] = key(choices=ALGO_SCHEMAS)
    arm: ArmConfig = key()
    task: TaskConfig = key()
    teacher: typing.Union[TeacherConfig, MPCTeacherConfig] = key(choices=TEACHER_SCHEMAS)
    budget: BudgetConfig = key()


# ---------------------------------------------------------------------------------------------
# the evaluate schema (scripts/evaluate.py key=value)
# ---------------------------------------------------------------------------------------------
def _out_dir(v) -> str | None:
    if v is None:
        return None
    d = os.path.dirname(os.path.abspath(v))
    return None if os.path.isdir(d) else f"its directory {d!r} does not exist"


AS_TEACHER_YAML = "as conf/teacher/<teacher_name>.yaml"


def _eval_ik_starts():  # evaluate.py: "paper" is the teacher's null (home at N <= 2, yaw above)
    return _ik_starts() + ("paper",)


@dataclass
class EvaluateConfig:
    policy: str = key(default="teacher", allowed="'teacher' or the path of an exported policy")
    arm: Optional[str] = key(choices=("n1", "n2", "n3"), null="the export's N, else n2",
                             default=None)
    task: Optional[str] = key(choices=("raw", "narrow", "widened"),
                              null="the export's task, else raw", default=None)
    episodes: int = key(ge=1, default=500)
    seed: int = key(ge=0, default=1000)
    batch: Optional[int] = key(ge=1, null="all episodes at once", default=None)
    mass_scale: float = key(gt=0, default=1.0)
    payload: float = key(ge=0, default=0.0)
    payload_step: int = key(ge=0, default=0)
    sensor_noise: float = key(ge=0, default=0.0)
    # the teacher's keys: null takes conf/teacher/<teacher_name>.yaml's value (its defaults)
    teacher_name: str = key(choices=("mpc", "lqr"), default="mpc")
    estimator: Optional[bool] = key(null=AS_TEACHER_YAML, default=None)
    gate_radius: Optional[float] = key(gt=0, null=AS_TEACHER_YAML, default=None)
    ik_starts: Optional[str] = key(choices=_eval_ik_starts, null=AS_TEACHER_YAML, default=None)
    ik_accept_tol: Optional[float] = key(ge=0, lt=0.01, null=AS_TEACHER_YAML, default=None)
    inertia_scaling: Optional[bool] = key(null=AS_TEACHER_YAML, default=None)
    diagnose: bool = key(default=False)
    action_gap: bool = key(default=False)
    out: Optional[str] = key(check=_out_dir, null="no file", default=None)
    threads: int = key(ge=1, default=1)
    # an .onnx export run as one compiled call per arm and decision (hybridrl.fast_policy /
    # robust.FastRobustPolicy): the deployment path whose latency bench_policy.py reports
    fast: bool = key(default=False)


def _student_onnx(v) -> str | None:
    if not str(v).endswith(".onnx"):
        return "must be the .onnx export of a student (hybridrl.policy.export)"
    return None if os.path.isfile(v) else "no such file"


def _t_i(v) -> str | None:
    return None if v == 0 or v >= 0.005 else "must be 0 (off) or >= dt = 0.005 s"


@dataclass
class ExportRobustConfig:
    """scripts/export_robust.py: a student composed with the disturbance observer
    (``hybridrl.robust``)."""
    student: str = key(check=_student_onnx, allowed="the path of a student's .onnx export",
                       default="models/n2_dagger_student_small.onnx")
    out: str = key(check=_out_dir, allowed="an output stem (.pt2, .onnx, .json are written)",
                   default="outputs/robust/robust_student")
    T_o: float = key(ge=0.005, default=0.04)
    T_o_bellows: float = key(ge=0.005, default=0.10)
    channels: str = key(choices=("all", "joints"), default="all")
    T_i: float = key(check=_t_i, allowed="0 (off) or >= 0.005 s", default=0.5)
    gate: float = key(gt=0, default=0.03)
    w_max: float = key(ge=0, default=0.03)
    observer: str = key(choices=("endpoint", "step"), default="endpoint")
    safety: bool = key(default=True)
    safety_margin: float = key(ge=0, default=0.08)
    brake_accel: float = key(gt=0, default=20.0)
    safety_gain: float = key(gt=0, default=20.0)
    onnx: bool = key(default=True)
    overwrite: bool = key(default=False)


# ---------------------------------------------------------------------------------------------
# the checker
# ---------------------------------------------------------------------------------------------
def check_train(cfg: dict) -> None:
    """Check a resolved train config (every key, its type and its range); raises
    :class:`ConfigError` naming the first bad key."""
    check(TrainConfig, cfg)


# the config groups (conf/ at the repository root links here); the YAML files hold every
# default of the train schema
CONF = Path(__file__).resolve().parent / "conf"


def typed(schema, cfg: dict):
    """The checked mapping ``cfg`` as an instance of the dataclass ``schema``: every section
    its own dataclass, ``algo`` and ``teacher`` the schema of their ``name``; leaf values as
    they are (lists stay lists).  ``cfg`` must have passed :func:`check` against ``schema``."""
    hints = typing.get_type_hints(schema)
    kw = {}
    for f in dataclasses.fields(schema):
        tp, v = hints[f.name], cfg[f.name]
        if dataclasses.is_dataclass(tp):
            v = typed(tp, v)
        elif isinstance(f.metadata.get("choices"), dict):
            v = typed(f.metadata["choices"][v["name"]], v)
        kw[f.name] = v
    return schema(**kw)


def as_dict(obj) -> dict:
    """A typed config back to the plain mapping it came from (``run_dir/config.yaml``, the
    config hash)."""
    return dataclasses.asdict(obj)


def train_config(cfg) -> "TrainConfig":
    """The typed train config the algorithms read (``cfg.fit.lr``, ``cfg.algo.rounds``): a
    :class:`TrainConfig` as it is, or a resolved mapping (``hybridrl.pipeline.config``), checked
    (:class:`ConfigError` naming the first bad key) and instantiated."""
    if isinstance(cfg, TrainConfig):
        return cfg
    check_train(cfg)
    return typed(TrainConfig, cfg)


def teacher_config(cfg=None):
    """A teacher's typed config: a ``TeacherConfig`` / ``MPCTeacherConfig`` as it is, or a
    mapping of overrides on ``conf/teacher/<name>.yaml`` (``name`` among them, else ``mpc``,
    conf/config.yaml's default): the YAML holds every default.  Checked by the teacher's schema:
    an unknown key or a bad value is a :class:`ConfigError` naming ``teacher.<key>``."""
    import yaml

    if isinstance(cfg, TeacherConfig):
        return cfg
    over = dict(cfg or {})
    name = over["name"] if "name" in over else "mpc"
    if name not in TEACHER_SCHEMAS:
        raise ConfigError(f"teacher.name={_show(name)}: expected one of "
                          f"{_choices_text(tuple(TEACHER_SCHEMAS))}")
    with open(CONF / "teacher" / f"{name}.yaml") as fh:
        full = {**yaml.safe_load(fh), **over}
    check(TEACHER_SCHEMAS[name], full, "teacher.")
    return typed(TEACHER_SCHEMAS[name], full)


def check(schema, cfg: dict, prefix: str = "") -> None:
    """Check ``cfg`` (a plain dict) against the dataclass ``schema``: no unknown key, no
    missing key, every value of its type and range.  ``prefix``: the dotted path of ``cfg``."""
    if not isinstance(cfg, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}={_show(cfg)}: expected a mapping "
                          f"of {_names(schema)}")
    fields = {f.name: f for f in dataclasses.fields(schema)}
    for k in cfg:
        if k not in fields:
            where = f" in {prefix.rstrip('.')}" if prefix else ""
            raise ConfigError(f"{prefix}{k}: unknown key; allowed{where}: {_names(schema)}")
    hints = typing.get_type_hints(schema)
    for name, f in fields.items():
        path = prefix + name
        tp, meta = hints[name], f.metadata
        if name not in cfg:
            raise ConfigError(f"{path}: missing; expected {describe(tp, meta)}")
        v = cfg[name]
        if dataclasses.is_dataclass(tp):
            check(tp, v, path + ".")
            continue
        if isinstance(meta.get("choices"), dict):  # a section checked by the schema of its name
            _dispatch(meta["choices"], v, path)
            continue
        if not _valid(tp, meta, v):
            raise ConfigError(f"{path}={_show(v)}: expected {describe(tp, meta)}")
        problem = meta["check"](v) if "check" in meta else None
        if problem:
            raise ConfigError(f"{path}={_show(v)}: {problem}")


def _dispatch(schemas: dict, v, path: str) -> None:
    if not isinstance(v, dict):
        raise ConfigError(f"{path}={_show(v)}: expected a mapping with a name in "
                          f"{_choices_text(tuple(schemas))}")
    name = v.get("name")
    if not isinstance(name, str) or name not in schemas:
        raise ConfigError(f"{path}.name={_show(name)}: expected one of "
                          f"{_choices_text(tuple(schemas))}")
    check(schemas[name], v, path + ".")


def keys(cfg: dict, schema=TrainConfig, prefix: str = ""):
    """Yield ``(dotted key, type, metadata)`` of every leaf key of ``cfg`` under ``schema``
    (``algo`` and ``teacher`` by their name)."""
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        tp, path = hints[f.name], prefix + f.name
        if dataclasses.is_dataclass(tp):
            yield from keys(cfg[f.name], tp, path + ".")
        elif isinstance(f.metadata.get("choices"), dict):
            yield from keys(cfg[f.name], f.metadata["choices"][cfg[f.name]["name"]], path + ".")
        else:
            yield path, tp, f.metadata


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)
            and math.isfinite(v))


def _optional(tp):
    """Optional[T] -> T, else None."""
    args = typing.get_args(tp)
    if typing.get_origin(tp) is typing.Union and type(None) in args:
        (rest,) = (a for a in args if a is not type(None))
        return rest
    return None


def _choices(meta):
    c = meta.get("choices")
    return c() if callable(c) else c


def _in_range(meta, v) -> bool:
    return (("ge" not in meta or v >= meta["ge"]) and ("gt" not in meta or v > meta["gt"])
            and ("le" not in meta or v <= meta["le"]) and ("lt" not in meta or v < meta["lt"]))


def _valid(tp, meta, v) -> bool:
    inner = _optional(tp)
    if inner is not None:
        return v is None or _valid(inner, meta, v)
    if tp is Any:
        return True
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        lo, hi = meta.get("length", (0, None))
        return (isinstance(v, list) and len(v) >= lo and (hi is None or len(v) <= hi)
                and all(_valid(item, {k: x for k, x in meta.items() if k != "length"}, x)
                        for x in v))
    if tp is dict:
        return isinstance(v, dict)
    ok = {int: _is_int, float: _is_number, bool: lambda x: isinstance(x, bool),
          str: lambda x: isinstance(x, str)}[tp](v)
    if not ok:
        return False
    if tp in (int, float) and not _in_range(meta, v):
        return False
    choices = _choices(meta)
    return choices is None or v in choices


def train_keys_help(cfg: dict) -> str:
    """``train.py --help``: the config groups with their options, then one line per key of
    the composed config ``cfg`` (``algo`` and ``teacher`` by their name): ``key=VALUE`` (the
    default that conf/ gives for these groups) and what it allows."""
    groups = sorted(p.name for p in CONF.iterdir() if p.is_dir())
    rows = ["groups (group=option; the defaults are conf/config.yaml's):"]
    rows += [f"  {g}=" + " | ".join(sorted(y.stem for y in (CONF / g).glob("*.yaml")))
             for g in groups]
    rows.append("keys (key=default for the groups given, allowed values):")
    for path, tp, meta in keys(cfg):
        v = cfg
        for part in path.split("."):
            v = v[part]
        rows.append(f"  {path}={_show(v, sep=',')}".ljust(36) + f"  {describe(tp, meta)}")
    return "\n".join(rows)


def keys_help(schema) -> str:
    """One line per key of a flat schema: ``name=DEFAULT  what it allows`` (a script's
    ``--help``)."""
    hints = typing.get_type_hints(schema)
    rows = []
    for f in dataclasses.fields(schema):
        d = f.default if f.default is not dataclasses.MISSING else "(required)"
        d = "null" if d is None else str(d).lower() if isinstance(d, bool) else d
        rows.append(f"  {f.name}={d}".ljust(28) + f"  {describe(hints[f.name], f.metadata)}")
    return "\n".join(rows)


def describe(tp, meta) -> str:
    """What a key allows, in words: ``"an integer >= 1"``, ``"null (every core) or ..."``."""
    if "allowed" in meta:
        return meta["allowed"]
    inner = _optional(tp)
    if inner is not None:
        null = f"null ({meta['null']})" if "null" in meta else "null"
        return f"{null} or {describe(inner, {k: v for k, v in meta.items() if k != 'null'})}"
    if dataclasses.is_dataclass(tp):
        return f"a mapping of {_names(tp)}"
    if isinstance(meta.get("choices"), dict):
        return f"a mapping with a name in {_choices_text(tuple(meta['choices']))}"
    choices = _choices(meta)
    if choices is not None and typing.get_origin(tp) is not list:
        return f"one of {_choices_text(choices)}"
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        lo, hi = meta.get("length", (0, None))
        n = (f"a list of {lo}..{hi}" if hi is not None else "a non-empty list of" if lo == 1
             else f"a list of at least {lo}" if lo else "a list of")
        if choices is not None:  # e.g. variants=[int8_dynamic,fp32_folded]
            return f"{n} items among {_choices_text(choices)}"
        plural = {int: "integers", float: "numbers", str: "strings"}.get(item, "items")
        rng = _range_text(meta)
        return f"{n} {plural}{' ' + rng if rng else ''}"
    base = {int: "an integer", float: "a number", bool: "true or false", str: "a string",
            dict: "a mapping", Any: "any value"}[tp]
    rng = _range_text(meta) if tp in (int, float) else ""
    return f"{base} {rng}" if rng else base


def _range_text(meta) -> str:
    lo = ("[", meta["ge"]) if "ge" in meta else ("(", meta["gt"]) if "gt" in meta else None
    hi = ("]", meta["le"]) if "le" in meta else (")", meta["lt"]) if "lt" in meta else None
    if lo and hi:
        return f"in {lo[0]}{lo[1]}, {hi[1]}{hi[0]}"
    if lo:
        return f"{'>=' if lo[0] == '[' else '>'} {lo[1]}"
    if hi:
        return f"{'<=' if hi[0] == ']' else '<'} {hi[1]}"
    return ""


def _choices_text(choices) -> str:
    return ", ".join(_show(c) for c in choices)


def _names(schema) -> str:
    return ", ".join(f.name for f in dataclasses.fields(schema))


def _show(v, sep: str = ", ") -> str:
    """A value as the command line writes it (null, true, 'text', [1, 2], {a: 1}); ``sep``
    between items (``","``: one shell word for a list of numbers)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + sep.join(_show(x, sep) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + sep.join(f"{k}: {_show(x, sep)}" for k, x in v.items()) + "}"
    return repr(v)


# ---------------------------------------------------------------------------------------------
# composing a Hydra command line without Hydra's own error handling
# ---------------------------------------------------------------------------------------------
def compose(conf_dir, overrides: list[str], config_name: str = "config") -> dict:
    """The resolved config of ``overrides`` as Hydra composes it from ``conf_dir``, with Hydra's
    and OmegaConf's errors (an unknown group option, an override that does not parse, a key
    Hydra cannot override, an interpolation that does not resolve) as one-line
    :class:`ConfigError` naming the override.  Not checked against the schema."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import (ConfigCompositionException, HydraException,
                              MissingConfigException, OverrideParseException)
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
            composed = hydra_compose(config_name, overrides=list(overrides))
        return OmegaConf.to_container(composed, resolve=True)
    except MissingConfigException as err:
        missing = str(err.missing_cfg_file or "")
        group, _, name = missing.rpartition("/")
        opts = sorted(err.options or [])
        if group and opts:
            raise ConfigError(f"{group}={name}: no such option (conf/{missing}.yaml); allowed: "
                              f"{', '.join(opts)}") from None
        raise ConfigError(_one_line(err)) from None
    except OverrideParseException as err:
        bad = next((o for o in overrides if _unparsable(o)), err.override)
        raise ConfigError(f"cannot parse the override {bad!r}: {str(err.message).splitlines()[0]} "
                          "(https://hydra.cc/docs/advanced/override_grammar/basic)") from None
    except ConfigCompositionException as err:
        cause = err.__cause__
        full = getattr(cause, "full_key", None)
        if full and isinstance(cause, OmegaConfBaseException) and "not in struct" in str(cause):
            raise ConfigError(_unknown_key(full)) from None
        raise ConfigError(_one_line(err)) from None
    except HydraException as err:
        raise ConfigError(_one_line(err)) from None
    except OmegaConfBaseException as err:
        where = getattr(err, "full_key", None)
        msg = str(getattr(err, "msg", "") or err).splitlines()[0]
        raise ConfigError(f"{where}: {msg}" if where else msg) from None


def _unknown_key(full_key: str) -> str:
    """The message for a key Hydra cannot override, with the keys of its section."""
    *parents, _ = full_key.split(".")
    schema, hints = TrainConfig, typing.get_type_hints(TrainConfig)
    for part in parents:
        tp = hints.get(part)
        if not dataclasses.is_dataclass(tp):  # not a section, or algo / teacher (by name)
            where = f"conf/{part}/<name>.yaml" if part in ("algo", "teacher") else "conf/"
            return f"{full_key}: unknown key (the keys are those of {where})"
        schema, hints = tp, typing.get_type_hints(tp)
    where = f" in {'.'.join(parents)}" if parents else ""
    return f"{full_key}: unknown key; allowed{where}: {_names(schema)}"


def _unparsable(override: str) -> bool:
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    try:
        OverridesParser.create().parse_overrides([override])
    except OverrideParseException:
        return True
    return False


def _one_line(err) -> str:
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    return " ".join(ln for ln in lines if not ln.startswith(("Config search path",
                                                              "provider=")))
