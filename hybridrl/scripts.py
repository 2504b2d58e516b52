"""One script of the repository's ``scripts/`` imported as a module by another (the latency
study runs ``bench_mpc.py`` and ``bench_policy.py`` in-process; ``figures.py hold --run`` runs
``hold_test.py``), by its path (the import system's search path is left alone)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def load_script(relpath: str):
    """``relpath`` under ``scripts/`` (e.g. ``"bench_mpc.py"``, ``"experiments/hold_test.py"``)
    -> the executed module, cached in ``sys.modules`` under ``hybridrl_script.<stem>``."""
    path = SCRIPTS / relpath
    if not path.is_file():
        raise FileNotFoundError(f"no script {path} (hybridrl.scripts.load_script needs the "
                                "repository's scripts/ beside the package: an editable install)")
    name = f"hybridrl_script.{path.stem}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[name]
        raise
    return mod
