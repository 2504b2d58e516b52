"""Static equilibria, linearizations and discretization of the coupled model.

* ``holding_inputs(p, q, z)``: the torques and pressures that hold configuration q at rest
  (gravity + elastic feedforward): tau_0 = G_theta(q), P_0 = (G_L(q) + F_elastic(L, z)) / A.
* ``equilibrium_state(p, q, z)``: the full state x* at rest at q with P = P_0.
* ``linearize_full(p, x, u)``: A = df/dx [6N x 6N], B = df/du [6N x 2N] of ``derivative``.
* ``linearize_slow(p, q, z)``: the two-timescale MPC's slow model, state [theta, theta', L, L']
  (per segment, 4N) with input [tau, P_cmd] (2N), pressure taken equal to its command.
* ``slow_derivative(p, x_slow, u_slow, z)``: that slow model itself (batched).
* ``discretize(A, B, dt)``: zero-order-hold discretization via the matrix exponential.

All functions take a single configuration or a batch (leading dimensions) and are meant to run
in float64.
"""

from __future__ import annotations

import torch

from ..layouts import StateLayout
from .dynamics import derivative, elastic_force, gravity, join_state
from .kresling import crease_force
from .params import ArmParams


def holding_inputs(p: ArmParams, q: torch.Tensor, z: torch.Tensor | None = None):
    """Gravity + elastic feedforward holding q at rest.  q: [..., 2N], z: [..., N] (default 0).

    Returns (tau_0 [..., N] in N m, P_0 [..., N] in Pa gauge).  P_0 may exceed P_max or be
    negative (a load the single-acting bellows cannot hold); callers check feasibility.  One
    configuration as a list of 2N floats (z: N floats) gives lists (the batch-1 controllers).
    """
    if isinstance(q, list):
        G, z = gravity(p, q), [0.0] * p.n if z is None else z
        return G[0::2], [(G_L + crease_force(p, L, z_i)) / p.area
                         for G_L, L, z_i in zip(G[1::2], q[1::2], z)]
    if z is None:
        z = torch.zeros(*q.shape[:-1], p.n, dtype=q.dtype, device=q.device)
    Q = gravity(p, q) + elastic_force(p, q, z)
    return Q[..., 0::2], Q[..., 1::2] / p.area


def equilibrium_state(p: ArmParams, q: torch.Tensor, z: torch.Tensor | None = None):
    """State x* [..., 6N] at rest at q with the holding pressures, and u* = [tau_0, 0]."""
    if z is None:
        z = torch.zeros(*q.shape[:-1], p.n, dtype=q.dtype, device=q.device)
    tau0, P0 = holding_inputs(p, q, z)
    x = join_state(p, q, torch.zeros_like(q), P0, z)
    u = torch.stack([tau0, torch.zeros_like(tau0)], -1).flatten(-2)
    return x, u


def linearize_full(p: ArmParams, x: torch.Tensor, u: torch.Tensor):
    """Continuous A = df/dx [..., 6N, 6N] and B = df/du [..., 6N, 2N] of ``derivative`` at (x, u).

    At z = 0 or L' = 0 the Bouc-Wen sign term is differentiated with sign'(0) = 0, |z|' = 0.
    Reverse mode under vmap: forward mode (jacfwd) of torch.linalg.solve under vmap returns
    wrong Jacobians for every batch element but the first in torch 2.13 (tests compare the
    batched result with single calls and finite differences).
    """
    xf, uf = x.reshape(-1, p.nx), u.reshape(-1, p.nq)
    A = torch.func.vmap(lambda xx, uu: torch.func.jacrev(lambda a: derivative(p, a, uu))(xx))(xf, uf)
    B = torch.func.vmap(lambda xx, uu: torch.func.jacrev(lambda b: derivative(p, xx, b))(uu))(xf, uf)
    return A.reshape(*x.shape[:-1], p.nx, p.nx), B.reshape(*x.shape[:-1], p.nx, p.nq)


def slow_state_indices(p: ArmParams) -> list:
    """Indices of [theta, theta', L, L'] per segment inside the full state x."""
    return StateLayout(p.n).slow


def slow_derivative(p: ArmParams, x_slow: torch.Tensor, u_slow: torch.Tensor,
                    z: torch.Tensor) -> torch.Tensor:
    """The slow model x_slow' = f_s(x_slow, u_slow): eq. (5) with P = P_cmd and z held.

    x_slow: [..., 4N] (per segment [theta, theta', L, L']), u_slow: [..., 2N] (per segment
    [tau, P_cmd]), z: [..., N] -> [..., 4N].  The two-timescale reduction of the MPC: no
    P' appears in eq. (5), so with the inner loop holding P at its command the pressure is an
    input; z is frozen on the slow time scale.
    """
    s = x_slow.unflatten(-1, (p.n, 4))
    uu = u_slow.unflatten(-1, (p.n, 2))
    x = torch.stack([s[..., 0], s[..., 1], s[..., 2], s[..., 3], uu[..., 1], z], -1).flatten(-2)
    u = torch.stack([uu[..., 0], torch.zeros_like(uu[..., 0])], -1).flatten(-2)
    f = derivative(p, x, u).unflatten(-1, (p.n, 6))
    return f[..., :4].flatten(-2)


def _slow_derivative(p: ArmParams, xs, us, z):
    """x_slow' with P = P_cmd.  xs: [4N], us: [2N] = [tau_i, P_cmd_i], z: [N]."""
    return slow_derivative(p, xs, us, z)


def linearize_slow(p: ArmParams, q: torch.Tensor, z: torch.Tensor | None = None,
                   method: str = "central", h: float = 1e-6):
    """Slow model about the equilibrium at q: A_s [4N, 4N], B_s [4N, 2N] (input [tau, P_cmd]).

    Also returns the equilibrium (x_slow*, u_slow* = [tau_0, P_0]) it was taken about.
    ``method="central"`` (default, the MPC's hot path when a reference changes): central
    differences with every perturbed point in one batched call of the model, step h on rad, m
    and their rates and h * 1e4 on N m and Pa (about 15x faster than autodiff here, agreeing to
    ~1e-8 relative); ``method="autodiff"``: automatic-differentiation Jacobians (exact to round-off).
    """
    if q.dim() != 1:
        raise ValueError(f"linearize_slow takes one configuration q: [2N], got shape {tuple(q.shape)}")
    if method not in ("central", "autodiff"):
        raise ValueError(f"method={method!r}; allowed: 'central', 'autodiff'")
    if z is None:
        z = torch.zeros(p.n, dtype=q.dtype, device=q.device)
    tau0, P0 = holding_inputs(p, q, z)
    xs = torch.stack([q[0::2], torch.zeros_like(tau0), q[1::2], torch.zeros_like(tau0)], -1)
    xs = xs.reshape(-1)
    us = torch.stack([tau0, P0], -1).reshape(-1)
    if method == "autodiff":
        # reverse mode (torch's forward mode scripts its decompositions with TorchScript, which
        # torch 2.13 deprecates); the Jacobians are small and square-ish, so it costs the same
        A = torch.func.jacrev(lambda a: _slow_derivative(p, a, us, z))(xs)
        B = torch.func.jacrev(lambda b: _slow_derivative(p, xs, b, z))(us)
        return A, B, xs, us
    nx, nu = xs.numel(), us.numel()
    w = torch.cat([xs, us])
    scale = torch.cat([torch.full((nx,), h, dtype=q.dtype, device=q.device),
                       torch.full((nu,), h * 1e4, dtype=q.dtype, device=q.device)])
    E = torch.diag(scale)
    W = torch.cat([w + E, w - E])  # [2 (nx + nu), nx + nu]
    f = slow_derivative(p, W[:, :nx], W[:, nx:], z.expand(W.shape[0], -1))
    J = ((f[:nx + nu] - f[nx + nu:]) / (2 * scale.unsqueeze(-1))).T  # [nx, nx + nu]
    return J[:, :nx].contiguous(), J[:, nx:].contiguous(), xs, us


def discretize(A: torch.Tensor, B: torch.Tensor, dt: float):
    """Zero-order hold: Ad = e^{A dt}, Bd = int_0^dt e^{A s} ds B (augmented matrix exponential).

    A: [..., n, n], B: [..., n, m] -> (Ad [..., n, n], Bd [..., n, m]).
    """
    n, m = A.shape[-1], B.shape[-1]
    Z = torch.zeros(*A.shape[:-2], n + m, n + m, dtype=A.dtype, device=A.device)
    Z[..., :n, :n] = A * dt
    Z[..., :n, n:] = B * dt
    E = torch.linalg.matrix_exp(Z)
    return E[..., :n, :n], E[..., :n, n:]
