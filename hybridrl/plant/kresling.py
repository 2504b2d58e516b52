"""Kresling bellows: geometry (eq. 1) and crease torque with Bouc-Wen hysteresis (eqs. 2-3).

All functions are batched over leading dimensions and follow the dtype/device of their inputs;
``phi_of_length``, ``dphi_dL``, ``crease_torque`` and ``crease_force`` also take Python floats
(``arrays.xp``; the controllers' batch-1 path).
Symbols follow the paper: ``phi`` twist angle (rad), ``L`` axial length (m), ``z`` Bouc-Wen state
(rad), ``K_phi`` crease stiffness, ``alpha`` elastic fraction, ``beta`` (= gamma, A = 2 beta).
"""

from __future__ import annotations

import math

import torch

from .arrays import clip, xp
from .params import ArmParams


def length_of_phi(p: ArmParams, phi: torch.Tensor) -> torch.Tensor:
    """eq. (1): L(phi) = sqrt(b^2 - 2R^2 (1 - cos(delta + phi))).  phi: [...] -> L: [...] (m)."""
    return torch.sqrt(p.b_crease**2 - 2 * p.R_plate**2 * (1 - torch.cos(p.delta + phi)))


def phi_of_length(p: ArmParams, L: torch.Tensor) -> torch.Tensor:
    """Inverse of eq. (1) on the branch delta + phi in [0, pi].  L: [...] (m) -> phi: [...] (rad)."""
    c = 1 - (p.b_crease**2 - L * L) / (2 * p.R_plate**2)
    return xp(L).arccos(clip(c, -1.0, 1.0)) - p.delta


def dphi_dL(p: ArmParams, L: torch.Tensor) -> torch.Tensor:
    """d(phi)/dL = -L / (R^2 sin(delta + phi)) from eq. (1).  L: [...] -> [...] (rad/m).

    Negative: extending the bellows untwists it.  Bounded on the box [L_min, L_max], which
    ``ArmParams`` checks lies strictly inside the geometry's reach.
    """
    c = 1 - (p.b_crease**2 - L * L) / (2 * p.R_plate**2)
    s = xp(L).sqrt(clip(1 - c * c, 1e-12))
    return -L / (p.R_plate**2 * s)


def phi_rest(p: ArmParams) -> float:
    """Rest twist phi_0 (rad): the twist at the crease rest length ``L_rest``."""
    c = 1 - (p.b_crease**2 - p.L_rest**2) / (2 * p.R_plate**2)
    return math.acos(c) - p.delta


def crease_torque(p: ArmParams, phi: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """eq. (2): tau = alpha K_phi (phi - phi_0) + (1 - alpha) K_phi z   (N m)."""
    return p.alpha * p.K_phi * (phi - phi_rest(p)) + (1 - p.alpha) * p.K_phi * z


def crease_force(p: ArmParams, L: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Axial crease force F_elastic = tau(phi(L), z) dphi/dL  (N), the eq. (5) term on L.

    Positive F_elastic acts like a load that shortens the bellows when L > L_rest.
    """
    return crease_torque(p, phi_of_length(p, L), z) * dphi_dL(p, L)


def bouc_wen_rate(p: ArmParams, L: torch.Tensor, Ld: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """eq. (3): z' = psi' [A - |z|^n (gamma + beta sign(psi' z))] with psi' = dphi/dL L'."""
    beta = p.beta_bw
    gamma, A = beta, 2 * beta
    psid = dphi_dL(p, L) * Ld
    return psid * (A - z.abs() ** p.n_bw * (gamma + beta * torch.sign(psid * z)))


def bouc_wen_update(p: ArmParams, z: torch.Tensor, dpsi: torch.Tensor) -> torch.Tensor:
    """Exact Bouc-Wen update for a twist increment ``dpsi`` (rad), for n = 1.

    Bouc-Wen is rate independent: dz/dpsi = A - |z| (gamma + beta sign(dpsi z)).  With
    gamma = beta and A = 2 beta it is piecewise linear in z, so the update has a closed form and
    stays in [-1, 1] for any increment (the explicit rate form is stiff: its rate is
    2 beta |psi'|, thousands per second at bellows speed).
      * loading  (z dpsi >= 0): |z| -> 1 - (1 - |z|) exp(-2 beta |dpsi|)
      * unloading (z dpsi < 0): z moves linearly at 2 beta per rad until it crosses 0, then loads.
    For n != 1 it falls back to a clamped explicit step.
    """
    beta = p.beta_bw
    if p.n_bw != 1.0:
        dz = dpsi * (2 * beta - z.abs() ** p.n_bw * (beta + beta * torch.sign(dpsi * z)))
        return (z + dz).clamp(-1.0, 1.0)
    s = torch.sign(dpsi)
    a = dpsi.abs()
    loading = z * s >= 0
    # remaining increment after an unloading branch reaches z = 0
    to_zero = z.abs() / (2 * beta)
    rem = torch.where(loading, a, (a - to_zero).clamp_min(0.0))
    start = torch.where(loading, z.abs(), torch.zeros_like(z))
    z_load = s * (1 - (1 - start) * torch.exp(-2 * beta * rem))
    z_unload = z + 2 * beta * dpsi
    crossed = (~loading) & (a > to_zero)
    z_new = torch.where(loading | crossed, z_load, z_unload)
    return torch.where(dpsi == 0, z, z_new)  # no twist, no change (sign(0) = 0 above)


def hysteretic_energy(p: ArmParams, z: torch.Tensor) -> torch.Tensor:
    """Energy stored in the Bouc-Wen element, (1 - alpha) K_phi z^2 / (2 A)  (J).

    With gamma = beta its rate is the input power (1-alpha) K_phi z psi' minus a dissipation
    (1-alpha) K_phi |z| z psi' (gamma + beta sign(psi' z)) / A >= 0, so total energy never grows.
    """
    return (1 - p.alpha) * p.K_phi * z * z / (2 * 2 * p.beta_bw)
