"""Summary statistics of timing samples, for every benchmark of the project (bench_policy.py,
bench_mpc.py, quantize.py, the latency study): one definition of "median" and "p95"."""

from __future__ import annotations

import numpy as np


def median_p95(samples, divisor: float = 1.0, unit: str = "us") -> dict:
    """``{"median_<unit>", "p95_<unit>"}`` of ``samples / divisor`` (e.g. ns samples with
    ``divisor=1e3`` for microseconds); non-finite samples (a failed call) are left out, and
    an empty set gives ``{}``."""
    a = np.asarray(samples, dtype=float) / divisor
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {}
    return {f"median_{unit}": float(np.median(a)), f"p95_{unit}": float(np.percentile(a, 95))}
