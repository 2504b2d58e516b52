"""Score a policy with the goal-reaching protocol, from Python or ``scripts/evaluate.py``.

    >>> import hybridrl
    >>> r = hybridrl.evaluate("models/n2_dagger_student.onnx", episodes=500, seed=1000)
    >>> r["success"]["rate"]                                              # doctest: +SKIP

The keys are ``scripts/evaluate.py``'s (``hybridrl.config.EvaluateConfig``: ``policy``,
``arm``, ``task``, ``episodes``, ``seed``, ``mass_scale``, ``payload``, ``sensor_noise``, the
teacher's options, ``fast``, ...); bad input raises :class:`hybridrl.config.ConfigError`
naming the key, before any work.  The result is the script's JSON object: ``config``, ``meta``,
``arm``, ``task`` and the protocol's summary (``success``, ``collision``, ``divergence``,
``final_distance_mm``, ...).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from hybridrl.config import ConfigError, EvaluateConfig, parse_keys, teacher_config
from hybridrl.envs.goals import GOAL_SAMPLERS
from hybridrl.eval.diagnostic import diagnose
from hybridrl.eval.protocol import PolicyAdapter, evaluate as run_protocol
from hybridrl.plant import presets
from hybridrl.teachers.goal_teacher import (FreshLabels, canonicalize, default_canon,
                                            ik_config, make_teacher_policy)

ARMS = {"n1": 1, "n2": 2, "n3": 3}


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
    except ImportError as err:  # a runtime the file needs is not installed
        raise ConfigError(f"policy={str(path)!r}: needs the module {err.name!r}, not installed "
                          "here (pip install onnxruntime)") from None
    except _load_errors() as err:
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        raise ConfigError(f"policy={str(path)!r}: not a readable exported policy "
                          f"({first})") from None


TEACHER_KEYS = ("estimator", "gate_radius", "ik_starts", "ik_accept_tol", "inertia_scaling")


def _teacher_cfg(cfg: dict):
    """The typed teacher config of ``cfg``: ``conf/teacher/<teacher_name>.yaml`` with the
    teacher's keys that ``cfg`` sets (not null; ``ik_starts=paper`` is the teacher's null)."""
    over = {k: cfg[k] for k in TEACHER_KEYS if cfg[k] is not None}
    if over.get("ik_starts") == "paper":
        over["ik_starts"] = None
    return teacher_config({"name": cfg["teacher_name"], **over})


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


def score(cfg: dict, progress=None, built=None) -> dict:
    """Evaluate the checked config ``cfg`` (:func:`parse`) -> the result dict.  progress: an
    optional callable given the number of env steps done (a progress bar's ``update``); built:
    ``build(cfg)`` if the caller made it already (a script checks the policy file first)."""
    torch.set_num_threads(int(cfg["threads"]))
    p, plant, task, pol, sampler, env_kwargs, meta = built or build(cfg)
    label_fn = None
    if cfg["action_gap"]:
        # the teacher's fresh solves: its config without the estimator (labels of one state)
        label_fn = FreshLabels(p, dataclasses.replace(_teacher_cfg(cfg), estimator=False), task)
    r = run_protocol(pol, plant, episodes=int(cfg["episodes"]), seed=int(cfg["seed"]),
                     goal_sampler=sampler, batch=cfg["batch"], env_kwargs=env_kwargs,
                     progress=progress, label_fn=label_fn)
    out = {"config": cfg, "meta": meta, "arm": f"n{p.n}", "task": task, **r.summary()}
    if cfg["diagnose"]:
        t = _teacher_cfg(cfg)
        q, _ = canonicalize(p, torch.as_tensor(r.records["p_goal"]), default_canon(task),
                            ik_config(t), starts=t.ik_starts)
        out["diagnostic"] = diagnose(p, r.records, q.numpy())
    return out


def _arg(k: str, v) -> str:
    """One ``key=value`` argument of a Python value (None: null; bools: true / false)."""
    if v is None:
        return f"{k}=null"
    if isinstance(v, bool):
        return f"{k}={str(v).lower()}"
    return f"{k}={v}"


def evaluate(policy: str | Path = "teacher", progress=None, **keys) -> dict:
    """Score ``policy`` (an exported ``.onnx`` / ``.pt2`` / ``.json`` student, or ``"teacher"``)
    as ``scripts/evaluate.py policy=... key=value ...`` does; the same goals for the same
    ``seed`` and ``episodes``.  keys: ``EvaluateConfig``'s (``episodes=500, seed=1000,
    payload=0.25, fast=True, ...``).  -> the script's JSON object as a dict."""
    argv = [_arg("policy", str(policy))] + [_arg(k, v) for k, v in keys.items()]
    return score(parse(argv), progress)
