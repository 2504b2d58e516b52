"""Polytropic lumped chamber (eq. 4), V_i(L_i) = V_dead + A L_i, single-acting bellows.

P is gauge pressure (Pa), mdot the valve mass flow into the chamber (kg/s).  Batched;
``volume`` and ``feedback_linearizing_flow`` also take Python floats (the controllers' batch-1
path).
"""

from __future__ import annotations

import torch

from .arrays import clip
from .params import ArmParams


def volume(p: ArmParams, L: torch.Tensor) -> torch.Tensor:
    """V(L) = V_dead + A L  (m^3)."""
    return p.V_dead + p.area * L


def effective_flow(p: ArmParams, P: torch.Tensor, mdot: torch.Tensor) -> torch.Tensor:
    """Valve flow after saturation at +-mdot_max; a vent cannot pull the chamber below atmosphere.

    mdot: [...] (kg/s).  Venting (mdot < 0) at P <= 0 gauge is cut to zero: single-acting bellows.
    """
    m = mdot.clamp(-p.mdot_max, p.mdot_max)
    return torch.where((P <= 0) & (m < 0), torch.zeros_like(m), m)


def pressure_rate(p: ArmParams, L, Ld, P, mdot):
    """eq. (4): P' = kappa RgT mdot / V - kappa (P + P_atm) A L' / V   (Pa/s)."""
    V = volume(p, L)
    return p.kappa * p.RgT * mdot / V - p.kappa * (P + p.P_atm) * p.area * Ld / V


def pressure_update(p: ArmParams, P, L_old, L_new, mdot, h):
    """One substep of eq. (4) split into its two terms.

    The volume term is integrated exactly, (P + P_atm) V^kappa = const, so with the valves shut
    the adiabatic invariant holds to round-off; the flow term is added with forward Euler.
    """
    ratio = volume(p, L_old) / volume(p, L_new)
    Pabs = (P + p.P_atm) * ratio**p.kappa
    Pabs = Pabs + h * p.kappa * p.RgT * mdot / volume(p, L_new)
    return Pabs.clamp_min(0.0) - p.P_atm


def gas_energy(p: ArmParams, L, P):
    """Energy of the gas and the displaced atmosphere, (P + P_atm) V / (kappa - 1) + P_atm V (J).

    Along an adiabatic change its rate is -P A L', the (gauge) power delivered to the piston.
    """
    V = volume(p, L)
    return (P + p.P_atm) * V / (p.kappa - 1) + p.P_atm * V


def feedback_linearizing_flow(p: ArmParams, L, Ld, P, P_cmd, lambda_P: float = 50.0):
    """Inner pressure loop: the valve flow that makes eq. (4) read P' = lambda_P (P_cmd - P).

    Inverting eq. (4): mdot = [V lambda_P (P_cmd - P) + kappa (P + P_atm) A L'] / (kappa RgT),
    then saturated at +-mdot_max (paper: lambda_P = 50 1/s at the 5 ms step).  All [..., N].
    """
    V = volume(p, L)
    m = (V * lambda_P * (P_cmd - P) + p.kappa * (P + p.P_atm) * p.area * Ld) / (p.kappa * p.RgT)
    return clip(m, -p.mdot_max, p.mdot_max)
