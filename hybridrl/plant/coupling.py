"""Coupling measures of eq. (5) for RQ2: normalized inertial coupling and the Coriolis share.

The configuration sampler, the normalized mass matrix r_ij = |M_ij| / sqrt(M_ii M_jj) and the
block statistics the calibration uses live in ``calibration`` (``sample_configurations``,
``normalized_mass_matrix``, ``coupling_stats``); this module adds what RQ2 reports beside them:

* the entries of a block without repeats (``block_entries``), for distributions and minima;
* the per-DOF mean coupling, the mean of r_ij over the 2N - 1 other DOFs j (``dof_row_means``);
* the control authority per DOF (``control_authority``): tau_max on a joint and A P_max on a
  bellows, the largest generalized force tau_gen = [tau_i, A P_i] of eq. (5) can reach with
  |tau_i| <= tau_max and 0 <= P_i <= P_max (single-acting bellows, gauge pressure);
* the Coriolis share (``coriolis_share``): |(C(q, q') q')_i| / authority_i per DOF.  C q' is
  quadratic in q', so the share scales with the square of the speed.
"""

from __future__ import annotations

import torch

from .dynamics import coriolis
from .params import ArmParams

BLOCKS = ("joint_joint", "bellows_bellows", "cross_class")


def block_index(p: ArmParams, block: str) -> tuple:
    """(rows, cols) q-indices of ``block`` ("joint_joint" | "bellows_bellows" | "cross_class").

    q order is [theta_1, L_1, theta_2, L_2, ...]: joints at even, bellows at odd indices; the
    cross-class block has joint rows and bellows columns.
    """
    jt, bl = list(range(0, p.nq, 2)), list(range(1, p.nq, 2))
    table = {"joint_joint": (jt, jt), "bellows_bellows": (bl, bl), "cross_class": (jt, bl)}
    if block not in table:
        raise ValueError(f"unknown block {block!r}; allowed: {list(BLOCKS)}")
    return table[block]


def block_entries(p: ArmParams, r: torch.Tensor, block: str) -> torch.Tensor:
    """Entries of ``block`` of r [..., 2N, 2N] without repeats -> [..., k].

    Square blocks (joint-joint, bellows-bellows): the N(N-1)/2 entries above the diagonal (r is
    symmetric, its diagonal is 1).  Cross-class: all N^2 entries (theta_i, L_j).
    """
    rows, cols = block_index(p, block)
    if block == "cross_class":
        return r[..., rows, :][..., cols].flatten(-2)
    pairs = [(rows[a], cols[b]) for a in range(len(rows)) for b in range(a + 1, len(cols))]
    if not pairs:
        return r.new_zeros(r.shape[:-2] + (0,))
    i, j = zip(*pairs)
    return r[..., list(i), list(j)]


def dof_row_means(r: torch.Tensor) -> torch.Tensor:
    """Mean coupling of each DOF to the others: mean_{j != i} r_ij.  r: [..., 2N, 2N] -> [..., 2N]."""
    n = r.shape[-1]
    if n < 2:
        raise ValueError(f"r has {n} DOF; the row mean needs at least 2")
    d = torch.diagonal(r, dim1=-2, dim2=-1)
    return (r.sum(-1) - d) / (n - 1)


def control_authority(p: ArmParams, dtype=torch.float64, device=None) -> torch.Tensor:
    """Largest generalized force per DOF [2N] in q order: tau_max (N m) on theta_i and
    A P_max (N) on L_i (tau_gen of eq. 5; the bellows push with A P_i, 0 <= P_i <= P_max)."""
    return torch.tensor([p.tau_max, p.area * p.P_max] * p.n, dtype=dtype, device=device)


def coriolis_share(p: ArmParams, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """|C(q, q') q'|_i / authority_i per DOF (a fraction, not %).

    q, qd: [..., 2N] (broadcast against each other) -> [..., 2N].
    """
    q, qd = torch.broadcast_tensors(q, qd)
    c = coriolis(p, q, qd)
    return c.abs() / control_authority(p, c.dtype, c.device)
