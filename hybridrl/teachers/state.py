"""Controller state shared by the two paths of ``PressureCommanding.act``.

The torch path keeps integrators, the previous target and the last commands as tensors [B, k];
the batch-1 path keeps them as lists of k Python floats (a new tensor for each of them at every
step would cost about as much as the float step itself).  A ``Kept`` attribute holds either
form and converts on the first read in the other form:

* reading the attribute (``c.I_th``, ``c.last_tau``) gives a tensor; a list becomes a float64
  tensor [1, k];
* ``floats(obj, name)`` gives the list; a tensor [1, k] becomes its k floats, a tensor of
  another batch reads as None (not started, as the torch code treats a batch change).

So the paths may alternate on one controller, and a caller that never reads ``last_tau`` never
pays for a tensor.
"""

from __future__ import annotations

import array

import torch


class Kept:
    """A state attribute that is a tensor to readers and may be written as a list of floats."""

    def __set_name__(self, owner, name):
        self.slot = "_kept_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        v = obj.__dict__.get(self.slot)
        if type(v) is list:
            v = obj.__dict__[self.slot] = torch.tensor([v], dtype=torch.float64)
        return v

    def __set__(self, obj, value):
        obj.__dict__[self.slot] = value


def floats(obj, name: str):
    """The ``Kept`` attribute ``name`` of ``obj`` as a list of floats (None: unset, batch != 1)."""
    slot = "_kept_" + name
    v = obj.__dict__.get(slot)
    if v is None or type(v) is list:
        return v
    if v.dim() != 2 or v.shape[0] != 1:
        return None
    v = obj.__dict__[slot] = v[0].tolist()
    return v


def row(values) -> torch.Tensor:
    """A new float64 tensor [1, k] holding the k floats ``values``."""
    return torch.frombuffer(array.array("d", values), dtype=torch.float64).view(1, -1)
