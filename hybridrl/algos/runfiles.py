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


class RunState:
    """The state file of a resumable loop (a fit's epochs, SAC's batches, TD3+BC's updates):
    ``st`` (plain numbers, strings, lists, tensors) and the ``state_dict`` of each named part
    (modules, optimizers, schedulers, agents: anything with ``state_dict`` /
    ``load_state_dict``; None: absent), written atomically and read back with
    ``weights_only=True`` (loading never runs code).

        rs = RunState(ck, actor=actor, opt=opt)
        st, saved = rs.load(st, resume=ctx.resume)   # the parts restored in place
        ...
        rs.save(st)                                   # after each completed unit of work
    """

    def __init__(self, path, **parts):
        self.path, self.parts = Path(path), parts

    def load(self, st: dict, resume: bool) -> tuple[dict, dict]:
        """With ``resume`` and a state file: every part's state restored, -> (the saved
        ``st``, the whole saved dict: extra entries such as ``best_actor``); else (st, {})."""
        if not (resume and self.path.exists()):
            return st, {}
        saved = torch.load(self.path, map_location="cpu", weights_only=True)
        for name, part in self.parts.items():
            if part is not None and saved.get(name) is not None:
                part.load_state_dict(saved[name])
        return saved["st"], saved

    def save(self, st: dict, **extra) -> None:
        """Write ``st``, every part's state and ``extra`` (plain data or tensors)."""
        torch_save_atomic({**{k: (p.state_dict() if p is not None else None)
                              for k, p in self.parts.items()}, "st": st, **extra}, self.path)
