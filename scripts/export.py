"""Export a student (.pt2, ONNX, JSON): ``python scripts/export.py checkpoint=... out=...``.

The program is ``hybridrl.cli.export`` (also the console command ``hybridrl-export``); its
docstring lists the keys.
"""

from hybridrl.cli.export import *  # noqa: F401,F403  (its names, for tests and scripts)
from hybridrl.cli.export import entry

if __name__ == "__main__":
    entry()
