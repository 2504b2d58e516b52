import math

import pytest
import torch

from hybridrl.eval.metrics import rate, settle_steps, wilson_interval


def test_wilson_known_values():
    # reference values of the Wilson score interval (z = 1.96)
    lo, hi = wilson_interval(81, 100)
    assert lo == pytest.approx(0.7222, abs=1e-4)
    assert hi == pytest.approx(0.8749, abs=1e-4)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    # 500 episodes near 93 %: about +-2 points, as the paper says
    lo, hi = wilson_interval(467, 500)
    assert 0.015 < (hi - lo) / 2 < 0.025


def test_wilson_bad_input():
    with pytest.raises(ValueError, match="n=0"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes=11"):
        wilson_interval(11, 10)


def test_rate_dict():
    r = rate(3, 4)
    assert r["rate"] == 0.75 and r["k"] == 3 and r["n"] == 4 and r["low"] < 0.75 < r["high"]


def _traj(pattern):
    d = torch.tensor([0.005 if c == "i" else 0.02 for c in pattern]).unsqueeze(1)
    return d


def test_settle_detector_counts():
    assert settle_steps(_traj("o" * 3 + "i" * 17 + "o" * 10)).item() == -1
    assert settle_steps(_traj("o" * 3 + "i" * 20 + "o" * 10)).item() == 3 + 19
    assert settle_steps(_traj("o" * 3 + "i" * 25)).item() == 3 + 19
    # leaves and re-enters: the streak restarts
    s = settle_steps(_traj("i" * 15 + "o" + "i" * 20))
    assert s.item() == 16 + 19
    # batched: columns are independent
    d = torch.cat([_traj("i" * 20 + "o" * 5), _traj("o" * 5 + "i" * 20)], 1)
    assert settle_steps(d).tolist() == [19, 24]


def test_settle_detector_shape_error():
    with pytest.raises(ValueError, match="\\[T, B\\]"):
        settle_steps(torch.zeros(5))
