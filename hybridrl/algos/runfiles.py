"""Run-state files written atomically (``hybridrl.files``: a temp file, then a rename), so that
an interrupted run never leaves a half-written file behind and ``resume`` can trust what it
finds; and the JSON-safe copy of results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .. import files


# ----------------------------------------------------------------------------------------------
def write_json(path, obj) -> None:
    """Write JSON atomically (numpy numbers and arrays, paths written as JSON values)."""
    files.write_json(path, obj, default=_json_default)


def json_safe(o):
    """A copy of ``o`` that strict JSON can hold: non-finite floats become null (JSON has no
    NaN); numpy and 0-d torch scalars become Python numbers; mappings and sequences
    recursively (keys as strings, as JSON writes them).  The one such helper of the project
    (run summaries, sweeps, model reports)."""
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, (bool, np.bool_)):
        return bool(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, torch.Tensor) and o.numel() == 1:
        return json_safe(o.item())
    if isinstance(o, (float, np.floating)):
        return float(o) if np.isfinite(o) else None
    return o


def read_json(path, default=None):
    path = Path(path)
    return json.loads(path.read_text()) if path.exists() else default


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    return str(o)


torch_save_atomic = files.torch_save_atomic
