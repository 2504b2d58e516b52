"""Failure diagnostics (paper, "Placed labels close half the gap").

Buckets rollouts of a policy by outcome and by three goal features — goal *reach* (distance of
p_goal from the base, m), canonical *bend* (norm of the pitch-joint angles of the goal's
canonical posture, rad) and canonical *base yaw* (|theta_1|, rad) — and reports settled success
per quartile of each feature, the *action gap* (mean |a_policy - a_teacher| along the policy's
own trajectory) on failures vs successes, and the final-distance distribution.  From the
buckets it proposes the *failing region* for hard-region DAgger: the quartile tails whose
success falls clearly below the rest, as thresholds in ``algo.hard_region``'s keys
(``reach_max``, ``bend_min``, ``yaw_min``, ...; a goal inside any of them counts).
"""

from __future__ import annotations

import numpy as np

from ..envs.goals import goal_features  # noqa: F401  (the one definition, re-exported)
from .protocol import OUTCOMES, SETTLED


# failing-region thresholds in the hard-region config's vocabulary (algo.hard_region)
_REGION_KEYS = {("reach", "below"): "reach_max", ("reach", "above"): "reach_min",
                ("bend", "below"): "bend_max", ("bend", "above"): "bend_min",
                ("base_yaw", "below"): "yaw_max", ("base_yaw", "above"): "yaw_min"}


def _quartile_table(values: np.ndarray, success: np.ndarray) -> list:
    edges = np.quantile(values, [0.0, 0.25, 0.5, 0.75, 1.0])
    rows = []
    for k in range(4):
        lo, hi = edges[k], edges[k + 1]
        m = (values >= lo) & ((values <= hi) if k == 3 else (values < hi))
        rows.append({"quartile": k + 1, "lo": float(lo), "hi": float(hi), "n": int(m.sum()),
                     "success": float(success[m].mean()) if m.any() else float("nan")})
    return rows


def diagnose(p, records: dict, q_canon: np.ndarray, margin: float = 0.05) -> dict:
    """Diagnostic report from ``EvalResult.records`` and the goals' canonical postures.

    margin: a quartile tail is *failing* if its success is more than ``margin`` below the
    success of the other three quartiles together.
    """
    outcome = records["outcome"]
    success = outcome == SETTLED
    feats = goal_features(p, records["p_goal"], q_canon)
    buckets = {name: _quartile_table(v, success) for name, v in feats.items()}
    region = {}
    for name, v in feats.items():
        rows = buckets[name]
        first, last = rows[0], rows[-1]
        rest_lo = success[v >= first["hi"]].mean() if (v >= first["hi"]).any() else np.nan
        rest_hi = success[v < last["lo"]].mean() if (v < last["lo"]).any() else np.nan
        if first["success"] < rest_lo - margin:
            region[_REGION_KEYS[(name, "below")]] = first["hi"]
        if last["success"] < rest_hi - margin:
            region[_REGION_KEYS[(name, "above")]] = last["lo"]
    fd = 1e3 * records["final_dist"]
    gap = records.get("action_gap")
    fail = ~success
    out = {
        "episodes": int(len(outcome)),
        "success": float(success.mean()),
        "outcomes": {OUTCOMES[c]: int((outcome == c).sum()) for c in OUTCOMES},
        "buckets": buckets,
        "failing_region": region,
        "final_distance_mm_failures": {
            "median": float(np.median(fd[fail])) if fail.any() else float("nan"),
            "within_30mm": float((fd[fail] < 30).mean()) if fail.any() else float("nan")},
        "median_streak_failures": float(np.median(records["max_streak"][fail]))
        if fail.any() else float("nan"),
    }
    if gap is not None and np.isfinite(gap).any():
        out["action_gap"] = {"failures": float(np.nanmean(gap[fail])) if fail.any() else float("nan"),
                             "successes": float(np.nanmean(gap[success])) if success.any()
                             else float("nan")}
    return out


def in_region(features: dict, region: dict) -> np.ndarray:
    """Goals inside a failing region (the union of its thresholds, ``combine: any``), with the
    region in the hard-region config's keys.  features from ``goal_features`` (numpy)."""
    inverse = {v: k for k, v in _REGION_KEYS.items()}
    n = len(next(iter(features.values())))
    m = np.zeros(n, dtype=bool)
    for key, thr in region.items():
        if key == "combine":
            continue
        name, side = inverse[key]
        m |= features[name] < thr if side == "below" else features[name] > thr
    return m
