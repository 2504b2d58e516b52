"""The configuration schema (hybridrl/config.py): every algo/arm/task/profile/teacher combination
of conf/ validates (so every YAML key is in the schema and every schema key in the YAML), unknown
and missing keys are refused, types are strict, and random bad values are refused with a
one-line message naming the key (hypothesis)."""

from __future__ import annotations

import copy
import itertools
import math
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from hybridrl import config as C
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
GROUPS = {g: sorted(p.stem for p in (CONF / g).glob("*.yaml"))
          for g in ("algo", "arm", "task", "profile", "teacher")}


@pytest.fixture(scope="module")
def train():
    return load_script("scripts/train.py", "train_script")


@pytest.fixture(scope="module")
def default_cfg():
    return C.compose(CONF, [])


def test_every_combination_of_the_groups_validates(train):
    combos = list(itertools.product(*GROUPS.values()))
    assert len(combos) == 5 * 3 * 3 * 2 * 2
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for combo in combos:
            over = [f"{g}={o}" for g, o in zip(GROUPS, combo)]
            cfg = OmegaConf.to_container(compose("config", overrides=over), resolve=True)
            before = copy.deepcopy(cfg)
            C.check_train(cfg)  # every key of the YAML in the schema, every schema key given
            train.validate(cfg)  # and the cross-field rules
            assert cfg == before  # validation never alters a config
            typed = C.train_config(cfg)  # the typed objects the algorithms read
            assert isinstance(typed.algo, C.ALGO_SCHEMAS[cfg["algo"]["name"]])
            assert isinstance(typed.teacher, C.TEACHER_SCHEMAS[cfg["teacher"]["name"]])
            assert isinstance(typed.fit, C.FitConfig) and typed.fit.lr == cfg["fit"]["lr"]
            assert C.as_dict(typed) == cfg  # every value carried, none added
            assert C.train_config(typed) is typed


def test_typed_config_is_read_as_attributes_and_has_no_defaults_of_its_own(default_cfg):
    typed = C.train_config(default_cfg)
    assert typed.budget.eval_seeds == default_cfg["budget"]["eval_seeds"]
    assert not hasattr(typed.fit, "get")  # a dataclass: no .get(key, default) fallback
    with pytest.raises(TypeError):  # every field required: the YAML holds the defaults
        C.FitConfig()
    bad = copy.deepcopy(default_cfg)
    bad["fit"]["lr"] = -1
    with pytest.raises(C.ConfigError, match="fit.lr=-1"):
        C.train_config(bad)


def test_teacher_config_takes_its_defaults_from_the_yaml():
    import yaml

    for name in GROUPS["teacher"]:
        yml = yaml.safe_load((CONF / "teacher" / f"{name}.yaml").read_text())
        t = C.teacher_config({"name": name})
        assert isinstance(t, C.TEACHER_SCHEMAS[name]) and C.as_dict(t) == yml
    t = C.teacher_config({"observer": False, "horizon": 10})
    assert (t.name, t.observer, t.horizon, t.observer_T) == ("mpc", False, 10, 0.01)
    assert C.teacher_config(t) is t
    with pytest.raises(C.ConfigError, match="teacher.observer_tau: unknown key"):
        C.teacher_config({"observer_tau": 0.02})
    with pytest.raises(C.ConfigError, match="teacher.horizon: unknown key"):
        C.teacher_config({"name": "lqr", "horizon": 25})  # the MPC's only
    with pytest.raises(C.ConfigError, match="teacher.ik_accept_tol=0.5"):
        C.teacher_config({"ik_accept_tol": 0.5})
    with pytest.raises(C.ConfigError, match="teacher.name='pid'"):
        C.teacher_config({"name": "pid"})


def test_registries_match_the_code_and_conf():
    from hybridrl.algos import ALGOS
    from hybridrl.policy import LOG_STD_MAX, LOG_STD_MIN

    assert set(C.ALGO_SCHEMAS) == set(ALGOS) == set(GROUPS["algo"])
    assert set(C.TEACHER_SCHEMAS) == set(GROUPS["teacher"])
    meta = {f.name: f.metadata for f in __import__("dataclasses").fields(C.SACFinetuneConfig)}
    assert (meta["init_log_std"]["ge"], meta["init_log_std"]["le"]) == (LOG_STD_MIN, LOG_STD_MAX)


@pytest.mark.parametrize("overrides,key", [
    (["+fit.foo=1"], "fit.foo"),
    (["+foo=1"], "foo"),
    (["+algo.foo=1"], "algo.foo"),
    (["algo=bc", "+algo.rounds=2"], "algo.rounds"),  # a key of another algorithm
    (["teacher=lqr", "+teacher.horizon=25"], "teacher.horizon"),  # the MPC's only
    (["+budget.frames=3"], "budget.frames"),
])
def test_unknown_keys_are_refused(overrides, key):
    cfg = C.compose(CONF, overrides)
    with pytest.raises(C.ConfigError, match=rf"^{key.replace('.', '[.]')}: unknown key; allowed"):
        C.check_train(cfg)


def test_hydra_errors_become_one_line_config_errors():
    for over, text in [(["algo=nope"], "algo=nope: no such option (conf/algo/nope.yaml); allowed: "
                                       "bc, dagger, sac_finetune, sac_her, td3bc"),
                       (["fit.foo=1"], "fit.foo: unknown key; allowed in fit: lr, "),
                       (["teacher.foo=1"], "teacher.foo: unknown key (the keys are those of "
                                           "conf/teacher/<name>.yaml)"),
                       (["fit.lr=["], "cannot parse the override 'fit.lr=['"),
                       (["fit.epochs=${nope}"], "fit.epochs: Interpolation key 'nope' not found")]:
        with pytest.raises(C.ConfigError) as e:
            C.compose(CONF, over)
        assert str(e.value).startswith(text) and "\n" not in str(e.value)


def test_missing_keys_and_sections_are_refused(default_cfg):
    cfg = copy.deepcopy(default_cfg)
    del cfg["fit"]["lr"]
    with pytest.raises(C.ConfigError, match=r"^fit\.lr: missing; expected a number > 0$"):
        C.check_train(cfg)
    cfg = copy.deepcopy(default_cfg)
    del cfg["budget"]
    with pytest.raises(C.ConfigError, match=r"^budget: missing"):
        C.check_train(cfg)
    cfg = copy.deepcopy(default_cfg)
    cfg["algo"]["name"] = "ppo"
    with pytest.raises(C.ConfigError, match=r"^algo\.name='ppo': expected one of 'bc', 'dagger'"):
        C.check_train(cfg)


@pytest.mark.parametrize("key,value,ok", [
    ("seed", 3, True), ("seed", 3.0, False), ("seed", "3", False), ("seed", True, False),
    ("fit.lr", 1, True), ("fit.lr", "0.001", False), ("fit.lr", float("nan"), False),
    ("fit.lr", float("inf"), False), ("fit.lr", False, False),
    ("progress", 1, False), ("progress", "true", False), ("progress", False, True),
    ("student.encode", 1, False), ("student.encode", "sincos", True),
    ("labeller.workers", None, True), ("labeller.workers", 0, False),
    ("student.widths", [8], True), ("student.widths", [8] * 9, False),
    ("student.widths", [8.0], False), ("student.widths", 8, False),
    ("budget.eval_seeds", [], False), ("algo.beta", [0.0, 0.5], True),
    ("algo.beta", [], False), ("algo.beta", None, False), ("algo.demo_noise", None, True),
    ("algo.hard_region", {"reach_max": 0.3, "combine": "all"}, True),
    ("algo.hard_region", {"combine": "all"}, False),
    ("algo.hard_region", {"reach_max": "far"}, False),
    ("algo.hard_region_rounds", [1, 2], True), ("algo.hard_region_rounds", [-1], False),
    ("env.train_plants", ["nominal", "payload0.25", "mass1.2"], True),
    ("env.train_plants", ["heavy"], False), ("teacher.canon", None, True),
    ("teacher.canon", "last", False),
])
def test_types_are_strict(default_cfg, key, value, ok):
    cfg = copy.deepcopy(default_cfg)
    _set(cfg, key, value)
    if ok:
        C.check_train(cfg)
    else:
        with pytest.raises(C.ConfigError, match=rf"^{key.replace('.', '[.]')}="):
            C.check_train(cfg)


def test_the_messages_say_what_is_allowed(default_cfg):
    def msg(key, value):
        cfg = copy.deepcopy(default_cfg)
        _set(cfg, key, value)
        with pytest.raises(C.ConfigError) as e:
            C.check_train(cfg)
        return str(e.value)

    assert msg("fit.lr", "abc") == "fit.lr='abc': expected a number > 0"
    assert msg("fit.val_frac", 1.0) == "fit.val_frac=1.0: expected a number in [0, 1)"
    assert msg("labeller.workers", -2) == ("labeller.workers=-2: expected null (the machine's "
                                           "CPU count) or an integer >= 1")
    assert msg("student.widths", [256, 0]) == ("student.widths=[256, 0]: expected a list of 1..8 "
                                               "integers in [1, 8192]")
    assert msg("fit.select", "loss") == ("fit.select='loss': expected one of 'last', 'val_mse', "
                                         "'success'")
    assert msg("resume", "yes") == "resume='yes': expected true or false"


def test_evaluate_defaults_pass_their_schema():
    C.check(C.EvaluateConfig, __import__("dataclasses").asdict(C.EvaluateConfig()))


# ---------------------------------------------------------------------------------------------
# property: random bad values for random keys are refused, naming the key, in one line
# ---------------------------------------------------------------------------------------------
def _set(cfg, dotted, value):
    *parents, last = dotted.split(".")
    for p in parents:
        cfg = cfg[p]
    cfg[last] = value


def _leaves():
    """(key, type, metadata) of every leaf of each algorithm's and teacher's default config."""
    out = {}
    for algo, teacher in itertools.product(GROUPS["algo"], GROUPS["teacher"]):
        cfg = C.compose(CONF, [f"algo={algo}", f"teacher={teacher}"])
        for k, tp, meta in C.keys(cfg):
            out[(algo, teacher, k)] = (tp, meta)
    return out


LEAVES = None
CONTAINERS = st.one_of(st.lists(st.just({"a": 1}), min_size=1, max_size=2),
                       st.dictionaries(st.just("zz"), st.just("zz"), min_size=1))
WORDS = st.text(alphabet="xyz!?", min_size=1, max_size=6)


def _bad_items(item, meta):
    """List items that the key's item type and range do not allow."""
    if item is int:
        bad = [st.floats(), st.booleans(), WORDS]
        if "ge" in meta:
            bad.append(st.integers(max_value=meta["ge"] - 1))
        if "le" in meta:
            bad.append(st.integers(min_value=meta["le"] + 1))
        return st.one_of(bad)
    return st.one_of(st.integers(), st.booleans(), WORDS)  # str items: conditions, not words


def _bad_values(tp, meta):
    """Values that no key of this type and metadata allows (by construction, not by asking the
    checker): wrong types, numbers out of range, strings that are no choice, bad list items."""
    import typing

    inner = C._optional(tp)
    base = inner if inner is not None else tp
    wrong = [CONTAINERS]
    if base is int:
        wrong += [st.floats(), st.booleans(), WORDS]
        if "ge" in meta:
            wrong.append(st.integers(max_value=math.ceil(meta["ge"]) - 1))
        if "le" in meta:
            wrong.append(st.integers(min_value=math.floor(meta["le"]) + 1))
    elif base is float:
        wrong += [st.booleans(), WORDS, st.sampled_from([math.nan, math.inf, -math.inf])]
        if "ge" in meta:
            wrong.append(st.floats(max_value=meta["ge"], exclude_max=True, allow_nan=False))
        if "gt" in meta:
            wrong.append(st.floats(max_value=meta["gt"], allow_nan=False))
        if "le" in meta:
            wrong.append(st.floats(min_value=meta["le"], exclude_min=True, allow_nan=False))
        if "lt" in meta:
            wrong.append(st.floats(min_value=meta["lt"], allow_nan=False))
    elif base is bool:
        wrong += [st.integers(), st.floats(), st.sampled_from(["true", "yes", "1"])]
    elif base is str:
        wrong += [st.integers(), st.floats(), st.booleans()]
        if "choices" in meta:  # a string that is no choice
            allowed = set(C._choices(meta))
            wrong.append(st.text(min_size=1, max_size=8).filter(lambda s: s not in allowed))
    elif typing.get_origin(base) is list:
        (item,) = typing.get_args(base)
        wrong += [st.integers(), st.booleans(), WORDS,
                  st.lists(_bad_items(item, meta), min_size=1, max_size=3)]
        lo, hi = meta.get("length", (0, None))
        if lo:
            wrong.append(st.just([]))
        if hi is not None:
            wrong.append(st.lists(st.just(1), min_size=hi + 1, max_size=hi + 3))
    elif base is dict:  # algo.hard_region: thresholds are not words
        wrong += [st.integers(), WORDS, st.lists(st.integers(), max_size=2)]
    else:  # Any (algo.beta): numbers outside [0, 1] and non-numbers
        wrong += [WORDS, st.floats(min_value=1, exclude_min=True, allow_nan=False),
                  st.floats(max_value=0, exclude_max=True, allow_nan=False)]
    return st.one_of(wrong)


@st.composite
def _bad_case(draw):
    global LEAVES
    if LEAVES is None:
        LEAVES = _leaves()
    where = draw(st.sampled_from(sorted(LEAVES)))
    tp, meta = LEAVES[where]
    return where, draw(_bad_values(tp, meta))


@settings(max_examples=300, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(_bad_case())
def test_random_bad_values_are_refused_naming_the_key(case):
    (algo, teacher, key), value = case
    cfg = copy.deepcopy(_base(algo, teacher))
    _set(cfg, key, value)
    with pytest.raises(C.ConfigError) as e:
        C.check_train(cfg)
    msg = str(e.value)
    assert msg.startswith(f"{key}=") and "\n" not in msg and len(msg) < 400


_BASES = {}


def _base(algo, teacher):
    if (algo, teacher) not in _BASES:
        _BASES[algo, teacher] = C.compose(CONF, [f"algo={algo}", f"teacher={teacher}"])
    return _BASES[algo, teacher]
