"""The one replay schema every learning algorithm reads and writes.

A *dataset* is a flat ``TensorDict`` of ``M`` transitions (``batch_size=[M]``) with the keys below
(shapes per transition; D = observation width, N = segments).  Teacher demonstrations, DAgger
aggregates and SAC replay all use it, so that a dataset written by one algorithm is readable by
every other (BC demonstrations seed DAgger; DAgger's aggregate seeds SAC fine-tuning and TD3+BC).

=====================================  ========  =============================================
key                                    shape     meaning
=====================================  ========  =============================================
``observation``                        [D]       the env's observation o_t (raw, unnormalized)
``action``                             [2N]      the action executed at o_t (normalized)
``teacher_action``                     [2N]      the teacher's label g^-1(pi*(o_t)) (normalized)
``sample_weight``                      [1]       fitting weight (1 + w_h in the hold phase)
``achieved_goal``                      [3]       p_ee at o_t (m)
``desired_goal``                       [3]       p_goal (m)
``goal_q``                             [2N]      canonical q_goal the teacher tracked
``state``                              [6N]      plant state x_t (for relabelling and labels)
``episode``                            [1]       global episode index (int64)
``step``                               [1]       step index within the episode (int64)
``round``                              [1]       DAgger round (0: teacher demos; -1: RL data)
``next/observation``                   [D]       o_{t+1}
``next/achieved_goal``                 [3]       p_ee at o_{t+1}
``next/desired_goal``                  [3]       p_goal (same as the root, relabelled by HER)
``next/state``                         [6N]      x_{t+1}
``next/reward``                        [1]       r_t (the env's reward)
``next/done``                          [1] bool  episode ended at t+1 (terminated | truncated)
``next/terminated``                    [1] bool  settled, collision or divergence at t+1
``next/truncated``                     [1] bool  step budget exhausted at t+1
``next/collision``, ``next/diverged``  [1] bool  failure flags at t+1 (for reward relabelling)
``next/settled``                       [1] bool  settled at t+1
=====================================  ========  =============================================

Optional (present only where it applies, kept by ``conform``): ``d_hat`` [2N], the estimator
teacher's disturbance estimate at x_t (N m, N; ``teachers.goal_labeller.estimator_trace``),
which its labels were solved with.

Storage: ``make_buffer`` (TorchRL ``ReplayBuffer`` on ``LazyTensorStorage`` or
``LazyMemmapStorage``); on disk, ``save_dataset``/``load_dataset`` (a tensordict memmap
directory, written to a temporary sibling and renamed into place, so a crash never leaves a
half-written dataset).  ``validate`` names the keys a dataset lacks.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer

from ..files import atomic_write

OBS, ACTION, TEACHER_ACTION, WEIGHT = "observation", "action", "teacher_action", "sample_weight"
ACHIEVED, DESIRED, GOAL_Q, STATE = "achieved_goal", "desired_goal", "goal_q", "state"
EPISODE, STEP, ROUND = "episode", "step", "round"
REWARD, DONE, TERMINATED, TRUNCATED = "reward", "done", "terminated", "truncated"
NEXT = "next"
D_HAT = "d_hat"
LABEL_JAC = "label_jac"  # d teacher_action / d x_slow, [M, 2N * 4N] (row-major [2N, 4N])
OPTIONAL_KEYS = {D_HAT: (lambda D, N: 2 * N, torch.float32),
                 LABEL_JAC: (lambda D, N: 8 * N * N, torch.float32)}

# key -> (width as a function of (D, N), dtype) ; width None means [1]
_FLOAT, _LONG, _BOOL = torch.float32, torch.int64, torch.bool
ROOT_KEYS = {
    OBS: (lambda D, N: D, _FLOAT),
    ACTION: (lambda D, N: 2 * N, _FLOAT),
    TEACHER_ACTION: (lambda D, N: 2 * N, _FLOAT),
    WEIGHT: (lambda D, N: 1, _FLOAT),
    ACHIEVED: (lambda D, N: 3, _FLOAT),
    DESIRED: (lambda D, N: 3, _FLOAT),
    GOAL_Q: (lambda D, N: 2 * N, _FLOAT),
    STATE: (lambda D, N: 6 * N, _FLOAT),
    EPISODE: (lambda D, N: 1, _LONG),
    STEP: (lambda D, N: 1, _LONG),
    ROUND: (lambda D, N: 1, _LONG),
}
NEXT_KEYS = {
    OBS: (lambda D, N: D, _FLOAT),
    ACHIEVED: (lambda D, N: 3, _FLOAT),
    DESIRED: (lambda D, N: 3, _FLOAT),
    STATE: (lambda D, N: 6 * N, _FLOAT),
    REWARD: (lambda D, N: 1, _FLOAT),
    DONE: (lambda D, N: 1, _BOOL),
    TERMINATED: (lambda D, N: 1, _BOOL),
    TRUNCATED: (lambda D, N: 1, _BOOL),
    "collision": (lambda D, N: 1, _BOOL),
    "diverged": (lambda D, N: 1, _BOOL),
    "settled": (lambda D, N: 1, _BOOL),
}
ALL_KEYS = [*ROOT_KEYS, *((NEXT, k) for k in NEXT_KEYS)]

# what each consumer needs (a subset of ALL_KEYS)
SUPERVISED_KEYS = [OBS, TEACHER_ACTION, WEIGHT, EPISODE, STEP, ROUND]
OFFPOLICY_KEYS = [OBS, ACTION, DESIRED, ACHIEVED, STATE, (NEXT, OBS), (NEXT, REWARD),
                  (NEXT, DONE), (NEXT, TERMINATED), (NEXT, ACHIEVED), (NEXT, STATE),
                  (NEXT, "collision"), (NEXT, "diverged")]


def _key_name(k) -> str:
    return "/".join(k) if isinstance(k, tuple) else k


def empty(D: int, N: int, M: int = 0) -> TensorDict:
    """A dataset of ``M`` zero transitions with every schema key (obs width D, N segments)."""
    td = TensorDict({}, batch_size=[M])
    for k, (w, dt) in ROOT_KEYS.items():
        td.set(k, torch.zeros(M, w(D, N), dtype=dt))
    nxt = TensorDict({}, batch_size=[M])
    for k, (w, dt) in NEXT_KEYS.items():
        nxt.set(k, torch.zeros(M, w(D, N), dtype=dt))
    td.set(NEXT, nxt)
    return td


def validate(td: TensorDictBase, required=None, N: int | None = None) -> None:
    """Raise KeyError naming every key of ``required`` (default: the whole schema) that ``td``
    lacks, and ValueError naming a key whose trailing width or dtype is wrong (with ``N``)."""
    required = ALL_KEYS if required is None else required
    have = set(td.keys(include_nested=True, leaves_only=True))
    missing = [_key_name(k) for k in required if k not in have]
    if missing:
        raise KeyError(f"dataset lacks schema keys {missing}; it has {sorted(map(_key_name, have))}")
    if td.batch_dims != 1:
        raise ValueError(f"dataset batch_size={tuple(td.batch_size)} must be flat [M]")
    D = td.get(OBS).shape[-1] if OBS in have else None
    for k in required:
        spec = NEXT_KEYS[k[1]] if isinstance(k, tuple) else ROOT_KEYS.get(k)
        if spec is None:
            continue
        w, dt = spec
        v = td.get(k)
        if v.dtype != dt:
            raise ValueError(f"dataset key {_key_name(k)!r} has dtype {v.dtype}, schema: {dt}")
        if N is not None and D is not None and v.shape[-1] != w(D, N):
            raise ValueError(f"dataset key {_key_name(k)!r} has width {v.shape[-1]}, schema: "
                             f"{w(D, N)} (D={D}, N={N})")


def conform(td: TensorDictBase, D: int, N: int) -> TensorDict:
    """A copy of ``td`` carrying every schema key: missing keys are filled with their defaults
    (zeros; ``sample_weight`` 1; ``action`` from ``teacher_action`` and vice versa), extra keys
    dropped, dtypes cast.  Use it to make a foreign dataset readable by every algorithm."""
    M = td.batch_size[0]
    out = empty(D, N, M)
    have = set(td.keys(include_nested=True, leaves_only=True))
    for k in ALL_KEYS:
        if k in have:
            out.set(k, td.get(k).to(out.get(k).dtype).reshape(out.get(k).shape))
    for k, (w, dt) in OPTIONAL_KEYS.items():
        if k in have:
            out.set(k, td.get(k).to(dt).reshape(M, w(D, N)))
    if WEIGHT not in have:
        out.set(WEIGHT, torch.ones(M, 1))
    if ACTION not in have and TEACHER_ACTION in have:
        out.set(ACTION, out.get(TEACHER_ACTION).clone())
    if TEACHER_ACTION not in have and ACTION in have:
        out.set(TEACHER_ACTION, out.get(ACTION).clone())
    return out


def cat(datasets) -> TensorDict:
    """Concatenate datasets (in order) along the transition dimension."""
    datasets = [d for d in datasets if d is not None]
    return torch.cat([d.to_tensordict() if hasattr(d, "to_tensordict") else d for d in datasets], 0)


def make_buffer(capacity: int, storage: str = "lazy_tensor", path: str | os.PathLike | None = None,
                batch_size: int | None = None, sampler=None, her: dict | None = None,
                generator=None):
    """A TorchRL replay buffer over the schema's tensordicts.

    storage: ``"lazy_tensor"`` (RAM, ``LazyTensorStorage``) or ``"lazy_memmap"`` (on disk under
    ``path``, ``LazyMemmapStorage``).  her: keyword args of TorchRL's ``HERReplayBuffer``
    (``reward_fn`` required) to get a hindsight-relabelling buffer instead.
    """
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity={capacity!r} must be a positive integer")
    if storage == "lazy_tensor":
        st = LazyTensorStorage(capacity)
    elif storage == "lazy_memmap":
        if path is None:
            raise ValueError("storage='lazy_memmap' needs path=")
        st = LazyMemmapStorage(capacity, scratch_dir=str(path))
    else:
        raise ValueError(f"storage={storage!r}; allowed: 'lazy_tensor', 'lazy_memmap'")
    kw = dict(storage=st, batch_size=batch_size)
    if sampler is not None:
        kw["sampler"] = sampler
    if her is not None:
        return _her_buffer_class()(**her, **kw)
    return TensorDictReplayBuffer(**kw) if generator is None else TensorDictReplayBuffer(
        **kw, generator=generator)


def _her_buffer_class():
    from torchrl.data import HERReplayBuffer

    class HERBuffer(HERReplayBuffer):
        """TorchRL's ``HERReplayBuffer`` with a plain-tuple episode-cache key.

        TorchRL 0.15 keys its episode-boundary cache on (len, the storage's last write cursor,
        is_full) and compares keys with ``!=``; once the storage has wrapped, the cursor is an
        index tensor, and two cursors of different lengths make the comparison raise ("The
        size of tensor a (5500) must match the size of tensor b (8000)", seen when a streaming
        SAC run filled its 1M buffer).  The cursor is summarized as (numel, first, last).
        """

        def _storage_cache_key(self, storage):
            cur = getattr(storage, "_last_cursor", None)
            if isinstance(cur, torch.Tensor):
                flat = cur.flatten()
                cur = (int(flat.numel()), int(flat[0]) if flat.numel() else -1,
                       int(flat[-1]) if flat.numel() else -1)
            elif isinstance(cur, slice):
                cur = (cur.start, cur.stop, cur.step)
            return (len(storage), cur, bool(getattr(storage, "_is_full", False)))

    return HERBuffer


def save_dataset(td: TensorDictBase, path: str | os.PathLike) -> Path:
    """Write dataset ``td`` to directory ``path`` atomically (temp dir, then rename)."""
    td = td.to_tensordict() if hasattr(td, "to_tensordict") else td
    return atomic_write(path, lambda tmp: td.memmap(str(tmp), num_threads=0))


def load_dataset(path: str | os.PathLike, required=None) -> TensorDict:
    """Read a dataset written by ``save_dataset`` into memory and validate it."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"no dataset at {path}")
    td = TensorDict.load_memmap(str(path)).to_tensordict()
    validate(td, required)
    return td


def save_buffer(rb: ReplayBuffer, path: str | os.PathLike) -> Path:
    """Write a replay buffer's contents (``rb[:]``, without TorchRL's ``index`` entry) as a
    dataset (atomic)."""
    return save_dataset(rb[:len(rb)].exclude("index"), path)


__all__ = ["ALL_KEYS", "OFFPOLICY_KEYS", "SUPERVISED_KEYS", "ROOT_KEYS", "NEXT_KEYS", "cat",
           "conform", "empty", "load_dataset", "make_buffer", "save_buffer", "save_dataset",
           "validate"]
