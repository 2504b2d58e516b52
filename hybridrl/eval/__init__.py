"""Evaluation: the settled-success protocol, confidence intervals, failure diagnostics."""

from .metrics import rate, settle_steps, wilson_interval

__all__ = ["rate", "settle_steps", "wilson_interval"]
