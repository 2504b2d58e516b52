"""Score a policy with the goal-reaching protocol: ``python scripts/evaluate.py policy=... episodes=500 seed=1000``.

The program is ``hybridrl.cli.evaluate`` (also the console command ``hybridrl-evaluate``); its
docstring lists the keys.
"""

from hybridrl.cli.evaluate import *  # noqa: F401,F403  (its names, for tests and scripts)
from hybridrl.cli.evaluate import entry

if __name__ == "__main__":
    entry()
