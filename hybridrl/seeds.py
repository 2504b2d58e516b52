"""Every seed the training pipeline derives from the run's ``seed``, in one table.

``derive(stream, seed, *index) -> int`` gives the seed of one random stream: the goals of a
rollout batch, a DAgger round's teacher mixing, a fit epoch's shuffle, the SAC exploration
noise, ...  Each stream's rule is written once here, so a reader sees which streams exist, what
indexes them and within which range of indices a stream never repeats a seed (``BOUNDS``,
checked by ``tests/test_seeds.py``).  The evaluation's goals are drawn by the protocol from its
own generator seeded with the evaluation seed (``hybridrl.eval.protocol``), not from here.

The rules are the affine maps the committed runs were made with (a prime factor per stream,
the index added), not ``numpy.random.SeedSequence`` spawn keys: SeedSequence would give
better-separated streams, but it would change every training draw and so every committed
student's training run could no longer be reproduced from its config.  New streams should use
:func:`spawn` (SeedSequence), which is what a fresh project would use for all of them.
"""

from __future__ import annotations

import numpy as np

# stream -> (rule, what the indices are); seed: the run's ``seed`` (conf/config.yaml)
STREAMS = {
    "demo_env": (lambda s, k: s * 7919 + k, "demonstration rollout batch k: its env (goals)"),
    "demo_noise": (lambda s: s * 7_717 + 11, "DART noise of the demonstrations"),
    "dagger_mix": (lambda s, k: s * 31 + k, "DAgger round k: the teacher mixing draws (beta)"),
    "dagger_env": (lambda s, k, j: s * 104_729 + 1000 * k + j,
                   "DAgger round k, rollout batch j: its env (goals)"),
    "dagger_fit": (lambda s, k: s + k, "DAgger round k: the fit's seed"),
    "selection": (lambda s: 90_000 + s,
                  "held-out selection rollouts (fit.select=success) and DAgger's round scores"),
    "fit_epoch": (lambda s, ep: s * 100_003 + ep, "the fit's shuffle of epoch ep"),
    "sac_explore": (lambda s, f=0: s * 13 + 1 + f,
                    "SAC exploration noise (stream: from frame f on resume)"),
    "sac_torch": (lambda s, k: s + k, "SAC's torch seed at batch (or frame) k"),
    "sac_env": (lambda s, k: s * 7_777 + k, "SAC collection env at batch (or episode) k"),
    "td3bc_batch": (lambda s, u: s * 7 + u, "TD3+BC minibatch draws from update u"),
}


# the index ranges within which a stream's seeds are distinct, for every run seed in
# [0, 10_000) and across run seeds too (a DAgger round's batch j < 1000, k < 104 rounds: the
# rule's factor 104_729 > 1000 k + j)
BOUNDS = {"demo_env": (7919,), "dagger_mix": (31,), "dagger_env": (104, 1000),
          "fit_epoch": (100_003,), "sac_env": (7_777,), "td3bc_batch": (7,)}


def derive(stream: str, seed: int, *index: int) -> int:
    """The seed of ``stream`` for the run seed ``seed`` and the stream's indices (``STREAMS``);
    a ``ValueError`` names an unknown stream."""
    if stream not in STREAMS:
        raise ValueError(f"seed stream {stream!r}; allowed: {', '.join(STREAMS)}")
    return int(STREAMS[stream][0](int(seed), *(int(i) for i in index)))


def spawn(seed: int, *key: int) -> int:
    """A 63-bit seed from ``numpy.random.SeedSequence(seed, spawn_key=key)``: independent
    streams for new code (module docstring)."""
    ss = np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))
