"""Quantize an exported student and score it in closed loop: ``python scripts/quantize.py policy=...``.

The program is ``hybridrl.cli.quantize`` (also the console command ``hybridrl-quantize``); its
docstring lists the keys.
"""

from hybridrl.cli.quantize import *  # noqa: F401,F403  (its names, for tests and scripts)
from hybridrl.cli.quantize import entry

if __name__ == "__main__":
    entry()
