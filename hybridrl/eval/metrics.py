"""Metrics of the goal-reaching protocol (paper, "Problem Setting"): settled success, the
settle detector, and binomial confidence intervals."""

from __future__ import annotations

import math

import torch


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054):
    """Wilson score interval for a binomial rate: (low, high), both in [0, 1].

    successes: count in 0..n; n >= 1.  z = 1.96 gives the 95 % interval.
    """
    if n <= 0:
        raise ValueError(f"n={n!r} must be a positive number of trials")
    if not (0 <= successes <= n):
        raise ValueError(f"successes={successes!r} must lie in [0, n={n}]")
    ph = successes / n
    den = 1 + z * z / n
    centre = (ph + z * z / (2 * n)) / den
    half = z * math.sqrt(ph * (1 - ph) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(successes: int, n: int) -> dict:
    """A rate with its Wilson 95 % interval: {"rate", "low", "high", "k", "n"}."""
    lo, hi = wilson_interval(successes, n)
    return {"rate": successes / n, "low": lo, "high": hi, "k": int(successes), "n": int(n)}


def settle_steps(dist: torch.Tensor, tol: float = 0.010, dwell: int = 20) -> torch.Tensor:
    """First step at which an episode has been within ``tol`` for ``dwell`` consecutive steps.

    dist: [T, B] distance to goal (m) per step (after each action).  Returns [B] long: the step
    index t (0-based) at which the dwell completes, or -1 if it never does.  The streak resets
    whenever the distance leaves the tolerance.
    """
    if dist.dim() != 2:
        raise ValueError(f"dist must be [T, B], got shape {tuple(dist.shape)}")
    inside = dist < tol
    streak = torch.zeros(dist.shape[1], dtype=torch.long, device=dist.device)
    done = torch.full((dist.shape[1],), -1, dtype=torch.long, device=dist.device)
    for t in range(dist.shape[0]):
        streak = torch.where(inside[t], streak + 1, torch.zeros_like(streak))
        newly = (streak >= dwell) & (done < 0)
        done = torch.where(newly, torch.full_like(done, t), done)
    return done
