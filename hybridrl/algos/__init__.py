"""Learning algorithms over one replay schema, one signature ``run(cfg, ctx) -> dict``.

``ALGOS`` maps a name to its ``run``: ``cfg`` is the resolved config (plain dict, see
``conf/``), ``ctx`` a ``common.Context`` (run directory, logger, teacher, labeller, env builder,
goal sampler, resume flag, progress bars).  The returned dict is the run's summary; its
``"actor"`` entry is the trained ``StudentActor`` (evaluated and exported by the caller).
"""

from __future__ import annotations

from . import bc, dagger, sac_finetune, sac_her, td3bc
from .common import Context

ALGOS = {
    "bc": bc.run,
    "dagger": dagger.run,
    "sac_her": sac_her.run,
    "sac_finetune": sac_finetune.run,
    "td3bc": td3bc.run,
}

__all__ = ["ALGOS", "Context"]
