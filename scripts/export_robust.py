"""Compose an exported student with the disturbance observer and export it as one stateful
policy (``hybridrl.robust``): ``<out>.pt2``, ``<out>.onnx``, ``<out>.json`` with the signature
(observation [B, D], carry [B, C]) -> (action [B, 2N], carry_next [B, C]).

    python scripts/export_robust.py student=models/n2_dagger_student_small.onnx \\
        out=models/n2_robust_student

Keys (``key=value``; types and ranges: ``hybridrl.config.ExportRobustConfig``):
  student      the student's .onnx export (its metadata fixes N, the task and the observation)
  out          output stem
  T_o, T_o_bellows   the observer's time constants (s), joints / bellows (default 0.04 / 0.10,
               the student's loop: docs/results.md section 6)
  channels     all | joints
  T_i, gate, w_max   the goal integrator: time constant (s, 0: off; default 0.5), gate (m,
               0.03) and largest goal shift (m, 0.03): hybridrl.robust.RobustPolicy
  observer     endpoint (default): the compact graph of hybridrl.robust_graph (the endpoint
               observer with closed-form rigid terms, ~45 ONNX nodes); step: the teacher's
               observer on the plant's own 5 ms step (hybridrl.robust.RobustPolicy, ~7,500 nodes)
  safety       true (default, endpoint only): the braking barrier on the pitch torques, in the
               graph; safety_margin (rad, 0.08), brake_accel (rad/s^2, 20), safety_gain
               (1/rad, 20): hybridrl.robust_graph.CompactRobustPolicy
  onnx         false: write the .pt2 and .json only
  overwrite    true: replace existing files at out (default: refuse)
Bad input is refused before any work, in one line, exit status 2.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


from hybridrl.cli import run_main
from hybridrl.cli.args import parse as parse_args
from hybridrl.config import ConfigError, ExportRobustConfig

PROG = "export_robust.py"


def _check(cfg: dict) -> None:
    stem = Path(cfg["out"])
    existing = [str(stem.with_suffix(s)) for s in (".pt2", ".onnx", ".json")
                if stem.with_suffix(s).exists()]
    if existing and not cfg["overwrite"]:
        raise ConfigError(f"out={cfg['out']!r}: {', '.join(existing)} exist; allowed: a new stem "
                          "or overwrite=true")


def parse(argv) -> dict | None:
    """The checked keys (``BadInput`` naming the key; None after ``--help``)."""
    return parse_args(PROG, ExportRobustConfig, argv, __doc__, _check)


def main(argv=None):
    cfg = parse(argv)
    if cfg is None:
        return None
    from hybridrl.robust import export_robust

    t0 = time.perf_counter()
    print(f"{PROG}: composing {cfg['student']} with the {cfg['observer']} observer (T_o "
          f"{cfg['T_o']} s, T_o_bellows {cfg['T_o_bellows']} s, goal integrator T_i {cfg['T_i']} s"
          f", safety {cfg['safety'] and cfg['observer'] == 'endpoint'})", file=sys.stderr)
    out = export_robust(cfg["student"], cfg["out"], T_o=cfg["T_o"],
                        T_o_bellows=cfg["T_o_bellows"], channels=cfg["channels"],
                        T_i=cfg["T_i"], gate=cfg["gate"], w_max=cfg["w_max"], onnx=cfg["onnx"],
                        observer=cfg["observer"], safety=cfg["safety"],
                        safety_margin=cfg["safety_margin"], brake_accel=cfg["brake_accel"],
                        safety_gain=cfg["safety_gain"])
    print(f"{PROG}: wrote {', '.join(out.values())} in {time.perf_counter() - t0:.0f} s",
          file=sys.stderr)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    run_main(main)
