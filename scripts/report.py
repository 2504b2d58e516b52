"""Regenerate the docs' tables and figures from the committed JSON run summaries.

    python scripts/report.py            # rewrite every <!-- report:NAME --> block (README.md,
                                        # models/README.md, docs/results.md)
    python scripts/report.py --figures  # also redraw the registered figures and stamp them
    python scripts/report.py --check    # change nothing; exit 1 naming each stale block/figure

The blocks and figures are registered in ``hybridrl/report.py`` (``BLOCKS``, ``FIGURES``).
"""

from __future__ import annotations

import argparse
import difflib
import os
import shlex
import subprocess
import sys
from pathlib import Path

from hybridrl import report

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if stale")
    ap.add_argument("--figures", action="store_true", help="redraw and stamp the figures too")
    ap.add_argument("--root", type=Path, default=ROOT,
                    help="the repository whose docs to check or write (default: this one)")
    ap.add_argument("--only", nargs="+", default=None, metavar="STEM",
                    help=f"with --figures: only these ({', '.join(report.FIGURES)})")
    a = ap.parse_args(argv)
    unknown = sorted(set(a.only or ()) - set(report.FIGURES))
    if unknown:
        ap.error(f"--only {' '.join(unknown)}: unknown figure (known: {', '.join(report.FIGURES)})")
    root = a.root.resolve()
    if not (root / "docs" / "paper.json").is_file():
        ap.error(f"--root {a.root}: not a hybridrl checkout (no docs/paper.json)")
    os.chdir(root)  # captions name files relative to the repository
    try:
        docs = report.render(root)
    except KeyError as err:
        print(f"report.py: {err.args[0]}", file=sys.stderr)
        return 2
    stale = 0
    for rel, (cur, new) in docs.items():
        if cur == new:
            continue
        stale += 1
        if a.check:
            diff = difflib.unified_diff(cur.splitlines(), new.splitlines(), f"{rel} (committed)",
                                        f"{rel} (from its JSON)", n=0, lineterm="")
            print("\n".join(list(diff)[:40]))
        else:
            (root / rel).write_text(new)
            print(f"wrote {rel}")
    if a.figures and not a.check:
        for stem, (sources, cmd) in report.FIGURES.items():
            if a.only and stem not in a.only:
                continue
            print(f"drawing {stem}: {cmd}", flush=True)
            argv_ = shlex.split(cmd)
            argv_[0] = sys.executable
            subprocess.run(argv_, check=True, cwd=root, stdout=subprocess.DEVNULL)
            report.stamp_png(root / "docs" / "figures" / f"{stem}.png",
                             report.sources_digest(root, sources), cmd)
    bad = report.stale_figures(root)
    for stem, why in bad:
        print(f"figure docs/figures/{stem}.png: {why} (python scripts/report.py --figures "
              f"--only {stem})")
    if a.check and (stale or bad):
        print(f"report.py: {stale} doc(s) and {len(bad)} figure(s) differ from their data; "
              "run python scripts/report.py --figures", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
