"""The same elementwise model terms on torch tensors or on Python floats.

The plant's elementwise functions (``kresling``, ``chamber``) and the controllers' per-channel
arithmetic (anti-windup, pressure loops, hysteresis compensation) run on torch tensors in
batched rollouts and on Python floats, one channel at a time, on the controllers' batch-1 path
(``hybridrl.teachers.pressure.PressureCommanding``): at batch one a torch op costs microseconds
of dispatch, a float operation tens of nanoseconds.  A function written with ``xp(a)`` and
``clip`` runs exactly the torch ops it ran before on a tensor.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import torch

FLOATS = SimpleNamespace(
    sqrt=math.sqrt, arccos=math.acos, abs=abs, minimum=min, maximum=max,
    where=lambda cond, a, b: a if cond else b,
    zeros_like=lambda a: 0.0, ones_like=lambda a: 1.0,
)
"""The array functions the shared code calls, for Python floats (``torch.where`` -> a
conditional expression, ``torch.minimum`` -> ``min``, ...)."""


def xp(a):
    """The namespace for ``a``: ``torch`` for a tensor, ``FLOATS`` for a Python float."""
    return torch if isinstance(a, torch.Tensor) else FLOATS


def clip(a, lo=None, hi=None):
    """min(max(a, lo), hi): ``Tensor.clamp`` for a tensor (bounds may be tensors), else floats."""
    if isinstance(a, torch.Tensor):
        return a.clamp(lo, hi)
    if lo is not None:
        a = max(a, lo)
    return a if hi is None else min(a, hi)
