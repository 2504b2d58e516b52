"""hybridrl: coupled modelling, control and policy distillation for hybrid rigid-pneumatic arms.

The Python API (imported on first use, so that ``import hybridrl`` stays light):

- ``hybridrl.train(overrides, run_dir=None) -> RunResult``: the training pipeline of
  ``scripts/train.py`` (``hybridrl.pipeline``);
- ``hybridrl.evaluate(policy, episodes=..., seed=..., **keys) -> dict``: the protocol's score of
  an export or the teacher, as ``scripts/evaluate.py`` gives it (``hybridrl.evaluation``);
- ``hybridrl.load_policy(path)``: an exported student (``.onnx``, checked ``.pt2``, ``.json``
  sidecar; ``hybridrl.policy``).
"""

__version__ = "0.1.0"

_API = {"train": "hybridrl.pipeline", "RunResult": "hybridrl.pipeline",
        "evaluate": "hybridrl.evaluation", "load_policy": "hybridrl.policy"}
__all__ = sorted(_API)


def __getattr__(name):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'hybridrl' has no attribute {name!r}")
