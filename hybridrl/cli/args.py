"""One command-line grammar for every script: Hydra-style ``key=value`` overrides, each key of
the script's schema (a dataclass written with :func:`key`), checked before any work.

The rules, the same in every script:

* every argument is ``key=value``; a value is YAML as in Hydra / OmegaConf dotlists: ``3``,
  ``0.5``, ``true``, ``null``, ``[1000,2000]``, ``'a string: quoted'`` (quote a string holding
  ``: ``, a comma or brackets, e.g. ``"title='N = 2: the student'"``);
* the same names for the same things: ``arm=n1|n2|n3`` (the arm's N), ``seed=INT``,
  ``seeds=[1000,2000]`` (a list, also for one seed: ``seeds=[1000]``), ``policy=PATH``,
  ``out=PATH``, ``threads=INT``, ``episodes=INT``, ``overwrite=true`` (replace a committed
  file);
* a flag is a boolean key: ``plot=true``, ``env=false`` (where a script had ``--no-env``);
* a list of files or items is one list-valued key: ``policies=[a.onnx,b.onnx]``;
* a script with subcommands names the one to run by a key, the first key of every one of its
  schemas (``figures.py figure=distill ...``, ``robust_students.py do=table ...``): keys differ
  per subcommand, ``figure=distill --help`` lists that one's;
* ``-h`` / ``--help``: the script's docstring and every key with its default and allowed values.

A bad argument (an unknown key, a value of the wrong type or range, a missing input file, a
committed output without ``overwrite=true``, a cross-key rule) raises
:class:`hybridrl.config.BadInput`: exit status 2 and one line ``"<prog>: error: <message>"``
naming the key, the value and what is allowed (``HYBRIDRL_DEBUG=1``: the original exception
with its traceback).  Scripts end with ``run_main(main)`` (:func:`hybridrl.cli.run_main`).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import subprocess
import sys
import typing
from dataclasses import dataclass
from pathlib import Path

from hybridrl import config
from hybridrl.config import ConfigError, plant_conditions  # noqa: F401  (a check= of scripts)

ROOT = Path(__file__).resolve().parents[2]
ARMS = ("n1", "n2", "n3")
ARMS_ANY = ("n1", "n2", "n3", "n4", "n5")  # every N the presets build (the benches)
HELP = ("-h", "--help")


def key(*, default=dataclasses.MISSING, **meta):
    """:func:`hybridrl.config.key` that also takes a list default (``seeds``: a fresh copy per
    parse)."""
    f = config.key(**meta)
    if isinstance(default, (list, dict)):
        f.default_factory = lambda d=default: copy.deepcopy(d)
    else:
        f.default = default
    return f


def arm(default="n2", choices=ARMS, **meta):
    """The ``arm`` key: ``n1``, ``n2`` or ``n3`` (a bench: up to ``n5``, ``ARMS_ANY``;
    ``null`` only where ``meta`` says what it means)."""
    return key(choices=choices, default=default, **meta)


def arm_n(value) -> int | None:
    """``"n3"`` -> 3 (None stays None)."""
    return None if value is None else int(str(value)[1:])


def seeds(default=(1000, 2000)):
    """The ``seeds`` key: a non-empty list of goal seeds."""
    return key(length=(1, None), ge=0, default=list(default))


def existing_file(v) -> str | None:
    """A ``check=``: ``None`` or the path of an existing file."""
    return None if v is None or os.path.isfile(v) else "no such file"


def existing_files(v) -> str | None:
    """A ``check=``: every item of a list is an existing file."""
    missing = [p for p in v or () if not os.path.isfile(p)]
    return f"no such file: {', '.join(map(repr, missing))}" if missing else None


def train_run(v) -> str | None:
    """A ``check=`` (``run_dir``): a ``scripts/train.py`` run directory (its config.yaml)."""
    if v is None:
        return "missing; allowed: a scripts/train.py run directory"
    return None if (Path(v) / "config.yaml").is_file() else "no config.yaml in it (a train.py run)"


def creatable(v) -> str | None:
    """A ``check=``: ``None`` or a path whose nearest existing ancestor is a directory (its
    directories can be made)."""
    if v is None:
        return None
    p = Path(os.path.abspath(v)).parent
    while not p.exists():
        p = p.parent
    return None if p.is_dir() else f"{str(p)!r} is not a directory"


def committed(path) -> bool:
    """``path`` (a file, or a directory with files) is tracked by the repository's git."""
    p = Path(os.path.abspath(path))
    try:
        rel = p.relative_to(ROOT)
    except ValueError:
        return False
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "--", str(rel)],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return p.exists()  # no git: an existing file of the repository counts as committed
    if out.returncode != 0:
        return p.exists()
    return bool(out.stdout.strip())


def refuse_committed(cfg: dict, name: str, *paths) -> None:
    """``ConfigError`` unless ``cfg["overwrite"]`` where one of ``paths`` (default: the value of
    key ``name``) is a committed file: a script never replaces one unless told."""
    paths = paths or (cfg[name],)
    hit = [str(p) for p in paths if p is not None and committed(p)]
    if hit and not cfg.get("overwrite"):
        raise ConfigError(f"{name}={cfg[name]!r}: would replace the committed "
                          f"{', '.join(hit)}; allowed: another path, or overwrite=true")


@dataclass
class TrackingKeys:
    """The keys the tracking experiments share (``rq1_pressure_loop.py``, ``rq3_tracking.py``,
    ``rq4_hysteresis.py``: each rewrites its section of the committed
    ``docs/results_tracking.md``)."""
    quick: bool = key(default=False)  # tiny budget (tests)
    out: str = key(check=creatable, allowed="a markdown file (its section is rewritten)",
                   default="docs/results_tracking.md")
    overwrite: bool = key(default=False)


def _default(f):
    if f.default is not dataclasses.MISSING:
        d = f.default
    elif f.default_factory is not dataclasses.MISSING:
        d = f.default_factory()
    else:
        return "(required)"
    # what --help shows is what the command line takes back (YAML flow, no spaces in a list)
    return d if isinstance(d, str) else config._show(d, sep=",")


def keys_help(schema) -> str:
    """One line per key: ``name=DEFAULT  what it allows`` (as :func:`hybridrl.config.keys_help`,
    with list defaults)."""
    hints = typing.get_type_hints(schema)
    return "\n".join(f"  {f.name}={_default(f)}".ljust(28) + "  "
                     + config.describe(hints[f.name], f.metadata)
                     for f in dataclasses.fields(schema))


def _select(argv, schemas: dict) -> str:
    """The subcommand: the value of the schemas' first key (``figure=distill``)."""
    name = dataclasses.fields(next(iter(schemas.values())))[0].name
    picked = [a.split("=", 1)[1] for a in argv if a.startswith(name + "=")]
    if not picked:
        raise ConfigError(f"{name}: missing; allowed: {', '.join(schemas)}")
    if picked[-1] not in schemas:
        raise ConfigError(f"{name}={picked[-1]!r}: allowed: {', '.join(schemas)}")
    return picked[-1]


def help_text(schema, doc: str | None = None) -> str:
    """``--help``: the docstring and the keys (every subcommand's for a dict of schemas)."""
    head = (doc or "").strip()
    if isinstance(schema, dict):
        body = "\n\n".join(f"{k}:\n{keys_help(s)}" for k, s in schema.items())
    else:
        body = keys_help(schema)
    return f"{head}\n\nkeys (key=default, allowed values):\n{body}".lstrip()


def parse(prog: str, schema, argv=None, doc: str | None = None, check=None) -> dict | None:
    """``argv`` (default ``sys.argv[1:]``) over ``schema``'s defaults -> the checked config
    (a dict), or None after printing the help on ``-h`` / ``--help``.

    ``schema``: a dataclass, or ``{name: dataclass}`` for subcommands chosen by their first
    key.  ``check(cfg)``: the script's own rules (input files, outputs, cross-key rules),
    raising :class:`ConfigError`.  Bad input raises :class:`hybridrl.config.BadInput` (exit 2,
    one line), before any work."""
    argv = list(sys.argv[1:] if argv is None else argv)
    with config.refuse_bad_input(prog):
        if isinstance(schema, dict) and any(a in HELP for a in argv):
            sub = [a for a in argv if a not in HELP]
            schema = schema[_select(sub, schema)] if sub else schema
        if any(a in HELP for a in argv):
            print(help_text(schema, doc))
            return None
        if isinstance(schema, dict):
            schema = schema[_select(argv, schema)]
        cfg = config.parse_keys(argv, schema)
        if check is not None:
            check(cfg)
    return cfg


def command(prog_path: str, cfg: dict, schema=None) -> str:
    """The command line that reproduces ``cfg`` (the keys that differ from ``schema``'s
    defaults; every key without a schema), in this grammar, for a JSON's ``command`` field."""
    import shlex

    defaults = dataclasses.asdict(schema()) if schema is not None else {}
    parts = [f"python {prog_path}"]
    for k, v in cfg.items():
        if k in defaults and defaults[k] == v:
            continue
        parts.append(shlex.quote(f"{k}={_value(v)}"))
    return " ".join(parts)


def _value(v) -> str:
    if isinstance(v, list):
        return "[" + ",".join(_value(x) for x in v) + "]"
    return "null" if v is None else str(v).lower() if isinstance(v, bool) else str(v)
