"""Score a policy with the goal-reaching protocol (paper, "Problem Setting").

    python scripts/evaluate.py policy=teacher arm=n2 task=raw episodes=500 seed=1000
    python scripts/evaluate.py policy=models/n2_dagger_student.pt2 episodes=500 seed=2000

Keys (Hydra-style ``key=value`` overrides):
  policy     ``teacher`` (the MPC teacher, or ``teacher_name=lqr``) or a path to an exported
             ``.pt2`` / ``.onnx`` / ``.json`` student (its metadata fixes N and the observation)
  arm        n1 | n2 | n3 (default: the export's N, else n2)
  task       raw | narrow | widened (default: the export's task, else raw)
  episodes   number of goals (500 per evaluation seed in the paper)
  seed       goal seed (evaluation seeds are 1000 and 2000)
  mass_scale, payload   plant perturbation (the policy's model stays nominal)
  payload_step  env step at which the payload attaches (default 0: loaded from the start)
  sensor_noise  scale S of the measurement noise model on what the policy sees (default 0;
             hybridrl.envs.goal_env.SENSOR_NOISE, docs/model.md)
  estimator, gate_radius   teacher integral action and its gate (m)
             (the teacher's keys: null, the default, takes conf/teacher/<teacher_name>.yaml's)
  ik_starts  teacher IK starts: yaw | home | paper (home at N <= 2, yaw above)
  ik_accept_tol  teacher IK: admit the lowest-residual posture below this many m when no start
             converges (0: the paper's rule, reject)
  inertia_scaling  MPC teacher: joint torque deviations scaled by M_jj(q) / M_jj(q_ref)
             (false: the paper's MPC)
  diagnose   true: also print the failure diagnostic (needs the goals' canonical postures)
  action_gap true: with diagnose, the teacher's fresh solve at every visited state, so the
             diagnostic reports the action gap |a - a*| on failures and successes (slow: one
             MPC solve per env and step)
  out        optional path of a JSON file for the result
The keys' types and ranges are ``hybridrl.config.EvaluateConfig``: bad input (a key, a value, a
missing or unreadable policy file) is refused before any work, in one line, exit status 2.
Prints a short table and, last, one JSON object.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from tqdm import tqdm

from hybridrl.cli import run_main
from hybridrl.config import BadInput, EvaluateConfig, refuse_bad_input  # noqa: F401
# the evaluation's parts live in hybridrl.evaluation (hybridrl.evaluate runs it from Python);
# importable from the script as before (robust_students.py, rollout_demo.py, tests)
from hybridrl.evaluation import (ARMS, _teacher_cfg, build, load, parse,  # noqa: F401
                                 score)

PROG = "evaluate.py"


def main(argv=None):
    """Bad input (a key, a value, the policy file) raises ``BadInput`` before any work: exit
    status 2 and one line naming it (``HYBRIDRL_DEBUG=1``: the traceback instead)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv):
        from hybridrl.config import EvaluateConfig, keys_help

        print(f"{__doc__.strip()}\n\nkeys (key=default, allowed values):\n"
              f"{keys_help(EvaluateConfig)}")
        return None
    with refuse_bad_input(PROG):
        cfg = parse(argv)
        torch.set_num_threads(int(cfg["threads"]))
        built = build(cfg)  # the policy file and the options checked before any work
    eps = int(cfg["episodes"])
    with tqdm(total=eps * 500, desc=f"evaluate seed {cfg['seed']}", unit="step", mininterval=2.0,
              file=sys.stderr) as bar:
        out = score(cfg, progress=bar.update, built=built)
    s, c, d = out["success"], out["collision"], out["divergence"]
    print(f"{'metric':<24}{'rate':>8}{'95% CI':>20}", file=sys.stderr)
    for name, v in (("settled success", s), ("collision", c), ("divergence", d)):
        print(f"{name:<24}{100 * v['rate']:>7.1f}%   [{100 * v['low']:5.1f}, "
              f"{100 * v['high']:5.1f}]", file=sys.stderr)
    print(f"{'mean steps to settle':<24}{out['mean_steps_to_settle']:>8.1f}", file=sys.stderr)
    print(f"{'median final dist (mm)':<24}{out['final_distance_mm']['median']:>8.2f}",
          file=sys.stderr)
    if cfg["out"]:
        Path(cfg["out"]).write_text(json.dumps(out, indent=2, default=float))
    print(json.dumps(out, default=float))
    return out


def entry() -> None:
    """``hybridrl-evaluate`` (``python scripts/evaluate.py``): bad input in one line, exit 2."""
    run_main(main)
