"""Train a policy: ``python scripts/train.py algo=dagger`` (Hydra; groups algo/, arm/, task/,
teacher/, profile/ under conf/; e.g. ``teacher=lqr profile=paper run_dir=runs/x resume=true``).

The command line of :mod:`hybridrl.pipeline` (where the pipeline lives; ``hybridrl.train`` runs
it from Python): checks the command line's config against the schema (``hybridrl.config``) and
the cross-field rules before Hydra starts (bad input: one line naming the key, exit status 2,
nothing created), runs the pipeline in Hydra's run directory (or ``run_dir=``), prints a short
summary, where the outputs are, the next three commands and, last, one JSON summary.
SIGINT / SIGTERM stop the run with the labeller pool closed.
"""

from __future__ import annotations

import json
import os
import signal
import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from hybridrl.cli import run_main
from hybridrl.config import BadInput, ConfigError, compose, debug, refuse_bad_input  # noqa: F401
# the pipeline's parts, importable from the script as before (tests, experiment scripts)
from hybridrl.pipeline import (CONF, EXTENDABLE, ROOT, build_context, human_summary,  # noqa: F401
                               portable_config, run_pipeline, validate)

PROG = "train.py"


def main(argv=None) -> None:
    """``python scripts/train.py [overrides]``.  The command line is composed and checked first,
    before Hydra creates its output directory: bad input raises ``BadInput`` (exit status 2, one
    line naming the key, nothing created; ``HYBRIDRL_DEBUG=1`` shows the traceback instead).
    ``--help`` lists the groups and every key with its default and allowed values (for the
    groups given beside it: ``algo=sac_her --help``).  With Hydra's own flags (``--cfg``,
    ``-m``, ...) Hydra parses the command line and the run checks its config before any work."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):  # the keys with their types and defaults
        from hybridrl.config import train_keys_help

        with refuse_bad_input(PROG):
            cfg = compose(CONF, [a for a in argv if a not in ("-h", "--help")])
        print(f"{__doc__.strip()}\n\nusage: {PROG} [group=option ...] [key=value ...]\n\n"
              f"{train_keys_help(cfg)}")
        return None
    if not any(a.startswith("-") for a in argv):
        with refuse_bad_input(PROG):
            validate(compose(CONF, argv))
    if debug():
        os.environ.setdefault("HYDRA_FULL_ERROR", "1")
    sys.argv = [sys.argv[0], *argv]
    hydra_main()


def _interrupt(signum, frame):
    """SIGTERM stops the run like Ctrl-C: the ``finally`` blocks close the labeller pool."""
    raise KeyboardInterrupt(signal.Signals(signum).name)


@hydra.main(config_path=str(CONF), config_name="config", version_base="1.3")
def hydra_main(dcfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    cfg = OmegaConf.to_container(dcfg, resolve=True)
    with refuse_bad_input(PROG):
        validate(cfg)  # as given: resume=true needs an explicit run_dir, not Hydra's new one
    run_dir = cfg.get("run_dir") or HydraConfig.get().runtime.output_dir
    cfg["run_dir"] = str(run_dir)
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        with refuse_bad_input(PROG):
            summary = run_pipeline(cfg, run_dir)
    except KeyboardInterrupt as err:
        name = str(err) or "SIGINT"
        print(f"{PROG}: interrupted by {name} (labeller pool closed); continue with "
              f"run_dir={run_dir} resume=true", file=sys.stderr)
        raise SystemExit(128 + int(getattr(signal, name, signal.SIGINT))) from None
    print(human_summary(summary))
    print(json.dumps(summary, default=str, allow_nan=False))


def entry() -> None:
    """``hybridrl-train`` (``python scripts/train.py``): bad input in one line, exit 2."""
    run_main(main)
