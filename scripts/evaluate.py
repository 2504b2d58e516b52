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
  ik_starts  teacher IK starts: yaw (default, as conf/teacher/mpc.yaml) | home | null (paper)
  ik_accept_tol  teacher IK: admit the lowest-residual posture below this many m when no start
             converges (default 0.005, as conf/teacher/mpc.yaml; 0: the paper's rule, reject)
  inertia_scaling  MPC teacher: joint torque deviations scaled by M_jj(q) / M_jj(q_ref)
             (default true, as conf/teacher/mpc.yaml; false: the paper's MPC)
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

import numpy as np
import torch
from tqdm import tqdm

from hybridrl.config import BadInput, ConfigError, EvaluateConfig, parse_keys, refuse_bad_input
from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.eval.diagnostic import diagnose
from hybridrl.eval.protocol import PolicyAdapter, evaluate
from hybridrl.plant import presets
from hybridrl.teachers.goal_teacher import (FreshLabels, canonicalize, default_canon,
                                            ik_config, make_teacher_policy)

ARMS = {"n1": 1, "n2": 2, "n3": 3}
PROG = "evaluate.py"


def parse(argv) -> dict:
    """``key=value`` arguments -> the checked config (``ConfigError`` naming the key)."""
    cfg = parse_keys(argv, EvaluateConfig)
    if cfg["action_gap"] and not cfg["diagnose"]:
        raise ConfigError("action_gap=true is part of the diagnostic: add diagnose=true")
    return cfg


def _load_errors() -> tuple:
    """What loading a file that is not an export raises (torch.jit, JSON, ONNX Runtime)."""
    errs = [RuntimeError, ValueError, OSError]
    try:
        from onnxruntime.capi import onnxruntime_pybind11_state as ort_state
    except ImportError:
        return tuple(errs)
    return tuple(errs + [v for v in vars(ort_state).values()
                         if isinstance(v, type) and issubclass(v, Exception)])


def load(cfg: dict):
    """The exported policy of ``cfg["policy"]``; a missing or unreadable file is a
    ``ConfigError`` naming it."""
    from hybridrl.policy import load_policy

    path = Path(cfg["policy"])
    if not path.is_file():
        raise ConfigError(f"policy={str(path)!r}: no such file")
    try:
        return load_policy(path, threads=int(cfg["threads"]))
    except FileNotFoundError as err:  # e.g. the export a .json sidecar points to
        raise ConfigError(f"policy={str(path)!r}: {err}") from None
    except _load_errors() as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ConfigError(f"policy={str(path)!r}: not a readable exported policy "
                          f"({first})") from None


def _teacher_cfg(cfg: dict) -> dict:
    """The teacher's keys of ``cfg`` (``hybridrl.teachers.goal_teacher``'s config)."""
    return {"name": cfg["teacher_name"], "estimator": cfg["estimator"],
            "gate_radius": cfg["gate_radius"], "ik_starts": cfg["ik_starts"],
            "ik_accept_tol": cfg["ik_accept_tol"], "inertia_scaling": cfg["inertia_scaling"]}


def build(cfg: dict):
    env_kwargs = {}
    if cfg["policy"] == "teacher":
        n = ARMS[cfg["arm"] or "n2"]
        task = cfg["task"] or "raw"
        p = presets(n)
        pol = make_teacher_policy(p, _teacher_cfg(cfg), task)
        meta = {"policy": "teacher", "teacher": cfg["teacher_name"]}
    else:
        path = Path(cfg["policy"])
        lp = load(cfg)
        meta = dict(lp.metadata)
        n = int(meta.get("N", ARMS.get(cfg["arm"] or "n2")))
        if cfg["arm"] is not None and ARMS[cfg["arm"]] != n:
            raise ConfigError(f"arm={cfg['arm']} but the export {path} is for N={n}; allowed: "
                              f"n{n} or no arm")
        task = cfg["task"] or meta.get("task") or "raw"
        env_kwargs = dict(meta.get("obs_options", {}))
        p = presets(n)
        kind = lp.kind
        if cfg["fast"]:  # the same network as one compiled call per arm (its own weights)
            if path.suffix != ".onnx":
                raise ConfigError(f"fast=true runs an .onnx export; got policy={str(path)!r}")
            try:
                if lp.stateful:
                    from hybridrl.robust import FastRobustPolicy

                    lp = FastRobustPolicy(path, threads=int(cfg["threads"]))
                else:
                    from hybridrl.fast_policy import FastPolicy

                    lp = FastPolicy(path)
            except ValueError as err:  # a network FastPolicy does not run (goal_error, ...)
                raise ConfigError(f"fast=true: {str(path)!r}: {err}") from None
            kind = f"{kind}, fast (numba)"
        pol = PolicyAdapter(lp)
        meta = {"policy": str(path), "kind": kind, **{k: meta.get(k) for k in
                                                           ("N", "task", "algo", "config_hash",
                                                            "robust")}}
    sampler = GOAL_SAMPLERS[task](p)  # goals of the nominal task
    plant = p.replace(mass_scale=float(cfg["mass_scale"]), payload=float(cfg["payload"]))
    if cfg["sensor_noise"] > 0 and cfg["policy"] == "teacher":
        raise ConfigError(f"sensor_noise={cfg['sensor_noise']}: the noise model acts on the "
                          "observation and the teacher reads the plant state; allowed: 0 with "
                          "policy=teacher")
    if cfg["sensor_noise"] > 0 and int(env_kwargs.get("history", 1)) > 1:
        raise ConfigError(f"sensor_noise={cfg['sensor_noise']}: {cfg['policy']} observes "
                          f"history={env_kwargs['history']} frames of the true state; allowed: 0")
    env_kwargs.update(payload_step=int(cfg["payload_step"]),
                      sensor_noise=float(cfg["sensor_noise"]))
    return p, plant, task, pol, sampler, env_kwargs, meta


def main(argv=None):
    """Bad input (a key, a value, the policy file) raises ``BadInput`` before any work: exit
    status 2 and one line naming it (``HYBRIDRL_DEBUG=1``: the traceback instead)."""
    with refuse_bad_input(PROG):
        cfg = parse(sys.argv[1:] if argv is None else argv)
        torch.set_num_threads(int(cfg["threads"]))
        p, plant, task, pol, sampler, env_kwargs, meta = build(cfg)
    eps = int(cfg["episodes"])
    label_fn = None
    if cfg["action_gap"]:
        t = _teacher_cfg(cfg)
        label_fn = FreshLabels(p, {k: t[k] for k in ("name", "ik_starts", "ik_accept_tol",
                                                     "inertia_scaling")}, task)
    with tqdm(total=eps * 500, desc=f"evaluate seed {cfg['seed']}", unit="step", mininterval=2.0,
              file=sys.stderr) as bar:
        r = evaluate(pol, plant, episodes=eps, seed=int(cfg["seed"]), goal_sampler=sampler,
                     batch=cfg["batch"], env_kwargs=env_kwargs, progress=bar.update,
                     label_fn=label_fn)
    out = {"config": cfg, "meta": meta, "arm": f"n{p.n}", "task": task, **r.summary()}
    if cfg["diagnose"]:
        q, _ = canonicalize(p, torch.as_tensor(r.records["p_goal"]), default_canon(task),
                            ik_config(_teacher_cfg(cfg)), starts=cfg["ik_starts"])
        out["diagnostic"] = diagnose(p, r.records, q.numpy())
    s, c = r.success, r.collision
    print(f"{'metric':<24}{'rate':>8}{'95% CI':>20}", file=sys.stderr)
    for name, v in (("settled success", s), ("collision", c), ("divergence", r.divergence)):
        print(f"{name:<24}{100 * v['rate']:>7.1f}%   [{100 * v['low']:5.1f}, "
              f"{100 * v['high']:5.1f}]", file=sys.stderr)
    print(f"{'mean steps to settle':<24}{r.mean_steps_to_settle:>8.1f}", file=sys.stderr)
    print(f"{'median final dist (mm)':<24}{r.final_distance_mm['median']:>8.2f}", file=sys.stderr)
    if cfg["out"]:
        Path(cfg["out"]).write_text(json.dumps(out, indent=2, default=float))
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    try:
        main()
    except BadInput as err:
        print(err, file=sys.stderr)
        raise SystemExit(err.code) from None
