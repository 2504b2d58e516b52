"""Train a policy: ``python scripts/train.py algo=dagger`` (Hydra overrides).

The program is ``hybridrl.cli.train`` (also the console command ``hybridrl-train``); its
docstring lists the keys.
"""

from hybridrl.cli.train import *  # noqa: F401,F403  (its names, for tests and scripts)
from hybridrl.cli.train import entry

if __name__ == "__main__":
    entry()
