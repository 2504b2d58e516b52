"""Print the model's calibration figures for the current parameters as one JSON object.

Every figure is computed by the model (``hybridrl.plant.calibration``), never typed in:
hysteresis loss on the cycling window, the chamber slopes dP'/dL' and dP'/dP at home, the
bellows' lightly damped mode and the fastest mode of the full linearization at home, the
normalized inertial coupling over collision-free configurations, the worst-case and median
holding pressures and the longest extension holdable within 0.8 P_max.  The paper's figure
for each key is printed under ``paper``.

    python scripts/model_report.py arm=n3                  # the figures (about a minute)
    python scripts/model_report.py arm=n3 calibrate=true   # also re-solve the free parameters
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from types import SimpleNamespace

import torch
from tqdm import tqdm

from hybridrl.algos.runfiles import json_safe
from hybridrl.cli import run_main
from hybridrl.cli.args import ARMS_ANY, arm, arm_n, key, parse
from hybridrl.config import ConfigError
from hybridrl.plant import presets
from hybridrl.plant import calibration as C


@dataclass
class Keys:
    arm: str = arm("n3", ARMS_ANY)
    configs: int = key(ge=1, default=4000)  # collision-free configurations (coupling, holding)
    seed: int = key(ge=0, default=0)  # seed of the configuration draw
    chunk: int = key(ge=1, default=250)  # configurations per progress step
    # re-solve K_phi, masses, b_crease, V_dead (N=3) and report the values next to the figures
    # they give (does not edit params.py)
    calibrate: bool = key(default=False)


def _check(a: dict) -> None:
    if a["calibrate"] and a["arm"] != "n3":
        raise ConfigError(f"calibrate=true solves the paper's N = 3 arm, got arm={a['arm']}; "
                          "allowed: arm=n3")


def main(argv=None):
    cfg = parse("model_report.py", Keys, argv, __doc__, _check)
    if cfg is None:
        return
    a = SimpleNamespace(**cfg, n=arm_n(cfg["arm"]))
    torch.set_num_threads(1)
    t0 = time.time()
    p = presets(a.n)
    out = {"n": a.n, "configs": a.configs, "seed": a.seed}

    if a.calibrate:
        pc, res = C.calibrate(p)
        pr = C.round_calibrated(pc)
        out["calibrated"] = {k: pr.to_dict()[k] for k in
                             ("K_phi", "m_motor", "m_ee", "b_crease", "V_dead")}
        out["calibration_residuals"] = res.fun.tolist()
        out["hysteresis_window_solved_mm"] = [1e3 * pr.L_rest,
                                              1e3 * C.solve_hysteresis_window(pr)]
        p = pr

    out.update(C.modal_figures(p))
    out["hysteresis_window_mm"] = [1e3 * v for v in C.HYSTERESIS_WINDOW]
    out["hysteresis_loss"] = C.hysteresis_loss(p)

    g = torch.Generator().manual_seed(a.seed)
    q = C.sample_configurations(p, a.configs, g)
    chunks = []
    for s in tqdm(range(0, a.configs, a.chunk), desc="mass matrices", unit="chunk"):
        chunks.append(C.normalized_mass_matrix(p, q[s:s + a.chunk]))
    r = torch.cat(chunks)
    out.update(C.coupling_stats(p, r))
    q_above = C.sample_configurations(p, a.configs, g, L_lo=p.L_rest)  # the goals' length box
    out.update(C.holding_figures(p, q, q_above))
    out["paper"] = C.PAPER
    out["wall_s"] = time.time() - t0
    print(json.dumps(json_safe(out)))


if __name__ == "__main__":
    run_main(main)
