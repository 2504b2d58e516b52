"""The one controller interface every teacher implements.

A controller is reset for a batch, then called at every 5 ms step with the plant state and the
target; it returns the raw plant input u = [tau_i, mdot_i] (q order).  Internal state
(integrators, held commands, QP warm starts) lives in the controller.  ``act_normalized``
returns the student's action [a_tau, a_P] through the exact inverse of the env's action map
(``hybridrl.actions.commands_to_action``) from the controller's torque and pressure commands.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class Controller(Protocol):
    """x: [B, 6N] plant state; target: [B, 2N] joint-space target q_d (or a reference sample)."""

    def reset(self, batch: int) -> None:
        """Clear internal state for ``batch`` independent rollouts."""

    def act(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Raw input u [B, 2N] = [tau_i, mdot_i] for this 5 ms step."""

    def act_normalized(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Normalized action [B, 2N] = [a_tau_i, a_P_i] in [-1, 1] for this step."""
