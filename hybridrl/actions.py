"""The goal-reaching MDP's action map and its exact inverse (paper, "Goal-conditioned MDP").

    tau_i = a_tau_i * tau_max,        P_cmd_i = (a_P_i + 1) / 2 * P_max,     a in [-1, 1]^{2N}

Actions are in q order, per segment [a_tau, a_P].  Shared by the environments (forward map) and
the teachers (inverse map, to label the student's normalized action).
"""

from __future__ import annotations

import torch

from .plant.params import ArmParams


def action_to_commands(p: ArmParams, a: torch.Tensor):
    """a: [..., 2N] in [-1, 1] -> (tau [..., N] in N m, P_cmd [..., N] in Pa)."""
    if a.shape[-1] != p.nq:
        raise ValueError(f"action has last dimension {a.shape[-1]}, expected 2N = {p.nq}")
    return a[..., 0::2] * p.tau_max, (a[..., 1::2] + 1) * 0.5 * p.P_max


def commands_to_action(p: ArmParams, tau: torch.Tensor, P_cmd: torch.Tensor,
                       clip: bool = True) -> torch.Tensor:
    """Exact inverse of ``action_to_commands``: (tau, P_cmd) [..., N] -> a [..., 2N].

    With ``clip`` the result is clipped to [-1, 1] (commands outside the limits saturate).
    """
    a = torch.stack([tau / p.tau_max, 2 * P_cmd / p.P_max - 1], -1).flatten(-2)
    return a.clamp(-1.0, 1.0) if clip else a
