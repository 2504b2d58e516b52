"""Import a script of the repository (``scripts/...``) as a module, for the tests that call its
``main`` or its functions directly."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relpath: str, name: str | None = None):
    """``relpath``: e.g. ``"scripts/experiments/robustness.py"`` -> the executed module."""
    path = ROOT / relpath
    spec = importlib.util.spec_from_file_location(name or path.stem, path)
    mod = importlib.util.module_from_spec(spec)
    # registered first: a script's key schema (a dataclass with string annotations) resolves
    # its types through sys.modules
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod
