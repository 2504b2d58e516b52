"""Plant perturbations for the robustness experiments (applied to the plant only).

``perturbed(p, kind, level)``:
* ``"mass_scale"``: every mass and inertia of the plant scaled by ``level`` (1.2, 1.4 in the
  paper: +20 %, +40 %), ``ArmParams.mass_scale``;
* ``"payload"``: a point mass of ``level`` kg at the end-effector point (0.10, 0.25 kg),
  ``ArmParams.payload``;
* ``"alpha"``: the crease elastic fraction alpha (RQ4 sweep, 0.80..0.985);
* ``"nominal"``: ``p`` unchanged (``level`` ignored).
The controllers keep the nominal parameter set as their model.

Conditions by name (``parse_condition``, ``plant_for``): ``nominal``, ``massX`` (masses and
inertias times X) and ``payloadX`` (X kg at the end effector), as the robustness experiments
and ``env.train_plants`` name them.
"""

from __future__ import annotations

import re

from ..plant.params import ArmParams

KINDS = ("nominal", "mass_scale", "payload", "alpha")


def perturbed(p: ArmParams, kind: str, level: float | None = None) -> ArmParams:
    """A copy of ``p`` with one perturbation applied (see module docstring)."""
    if kind == "nominal":
        return p
    if kind not in KINDS:
        raise ValueError(f"unknown perturbation kind {kind!r}; allowed: {list(KINDS)}")
    if level is None:
        raise ValueError(f"perturbation {kind!r} needs a level")
    level = float(level)
    if kind == "mass_scale":
        if not level > 0:
            raise ValueError(f"mass_scale level={level!r} must be > 0")
        return p.replace(mass_scale=p.mass_scale * level)
    if kind == "payload":
        if not level >= 0:
            raise ValueError(f"payload level={level!r} kg must be >= 0")
        return p.replace(payload=level)
    if not (0 < level <= 1):
        raise ValueError(f"alpha level={level!r} must lie in (0, 1]")
    return p.replace(alpha=level)


def parse_condition(name: str):
    """``nominal`` | ``massX`` | ``payloadX`` -> (perturbation kind, level)."""
    if name == "nominal":
        return "nominal", None
    m = re.fullmatch(r"(mass|payload)(\d+(?:\.\d*)?)", str(name))
    if m is None:
        raise ValueError(f"condition {name!r}; allowed: nominal, massX (mass and inertia scale X "
                         f"> 0, e.g. mass1.2), payloadX (X kg >= 0, e.g. payload0.25)")
    kind = "mass_scale" if m.group(1) == "mass" else "payload"
    level = float(m.group(2))
    if kind == "mass_scale" and not level > 0:
        raise ValueError(f"condition {name!r}: mass scale {level} must be > 0")
    return kind, level


def plant_for(p_nominal: ArmParams, name: str) -> ArmParams:
    """The perturbed plant of condition ``name`` (the controllers keep ``p_nominal``)."""
    kind, level = parse_condition(name)
    return perturbed(p_nominal, kind, level)
