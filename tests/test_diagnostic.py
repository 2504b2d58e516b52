import numpy as np
import torch

from hybridrl.eval.diagnostic import diagnose, goal_features, in_region
from hybridrl.eval.protocol import SETTLED, TIMEOUT
from hybridrl.plant import presets


def test_diagnostic_finds_the_failing_region():
    p = presets(3)
    rng = np.random.default_rng(0)
    G = 400
    p_goal = rng.normal(size=(G, 3))
    p_goal *= rng.uniform(0.2, 0.4, (G, 1)) / np.linalg.norm(p_goal, axis=1, keepdims=True)
    q = np.zeros((G, 6))
    q[:, 0] = rng.uniform(-np.pi, np.pi, G)
    q[:, 2] = rng.uniform(-1.5, 1.5, G)
    feats = goal_features(p, p_goal, q)
    # failures only on near goals: the nearest quartile must be diagnosed, nothing else
    near = feats["reach"] < np.quantile(feats["reach"], 0.25)
    outcome = np.where(near & (rng.uniform(size=G) < 0.6), TIMEOUT, SETTLED)
    rec = {"outcome": outcome, "p_goal": p_goal, "final_dist": rng.uniform(0, 0.03, G),
           "max_streak": rng.integers(0, 20, G), "action_gap": np.where(outcome == SETTLED, 0.3, 0.6)}
    d = diagnose(p, rec, q)
    assert set(d["failing_region"]) == {"reach_max"}
    assert abs(d["failing_region"]["reach_max"] - np.quantile(feats["reach"], 0.25)) < 1e-12
    assert d["buckets"]["reach"][0]["success"] < 0.6 < d["buckets"]["reach"][3]["success"]
    assert abs(d["action_gap"]["failures"] - 0.6) < 1e-12
    assert abs(d["action_gap"]["successes"] - 0.3) < 1e-12
    m = in_region(feats, d["failing_region"])
    assert abs(int(m.sum()) - int(near.sum())) <= 1
    # the proposed region is directly a hard-region DAgger config: the same goals inside
    from hybridrl.algos.common import RegionGoalSampler

    rs = RegionGoalSampler(None, p, dict(d["failing_region"]))
    inside = rs.inside(torch.as_tensor(p_goal), torch.as_tensor(q)).numpy()
    np.testing.assert_array_equal(inside, m)
