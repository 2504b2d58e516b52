"""Gravity + elastic feedforward with optional hysteresis compensation (paper, "Controller suite").

    tau_0 = G_theta(q_ref),    P_0 = (G_L(q_ref) + F_elastic(L_ref, z = 0)) / A       (eq. 5 at rest)

and, with ``hysteresis_comp``, the Bouc-Wen part of the crease torque (eq. 2) mapped to an
axial force through d(phi)/dL (eq. 1) at the bellows' current length and added to P_0:

    P_0 += (1 - alpha) K_phi z dphi/dL(L) / A.

This is exactly the z-term of F_elastic = tau(phi, z) dphi/dL that the holding pressure at z = 0
leaves out, so with the compensation the feedforward holds q_ref for the plant's current z.
"""

from __future__ import annotations

import torch

from ..plant.kresling import dphi_dL
from ..plant.linearize import holding_inputs
from ..plant.params import ArmParams


def hysteresis_pressure(p: ArmParams, z, L):
    """(1 - alpha) K_phi z dphi/dL(L) / A (Pa): the Bouc-Wen part of the crease torque (eq. 2)
    as a pressure through eq. (1).  z, L: [..., N] tensors, or one bellows' floats."""
    return (1 - p.alpha) * p.K_phi * z * dphi_dL(p, L) / p.area


def feedforward(p: ArmParams, q_ref: torch.Tensor, z: torch.Tensor | None = None,
                hysteresis_comp: bool = False, L: torch.Tensor | None = None):
    """q_ref: [B, 2N], z: [B, N] or None, L: [B, N] current lengths (default q_ref's lengths).

    Returns (tau_0 [B, N] in N m, P_0 [B, N] in Pa gauge, not clipped).
    """
    if q_ref.shape[-1] != p.nq:
        raise ValueError(f"q_ref has last dimension {q_ref.shape[-1]}, expected 2N = {p.nq}")
    tau0, P0 = holding_inputs(p, q_ref)
    if hysteresis_comp:
        if z is None:
            raise ValueError("hysteresis_comp=True needs the Bouc-Wen state z [B, N]")
        Lc = q_ref[..., 1::2] if L is None else L
        P0 = P0 + hysteresis_pressure(p, z, Lc)
    return tau0, P0
