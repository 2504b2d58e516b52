"""Regenerate the docs' tables and figures from the committed JSON run summaries.

    python scripts/report.py               # rewrite every <!-- report:NAME --> block (README.md,
                                           # models/README.md, docs/results.md)
    python scripts/report.py figures=true  # also redraw the registered figures and stamp them
    python scripts/report.py figures=true only=[latency,hold_test]   # only those figures
    python scripts/report.py check=true    # change nothing; exit 1 naming each stale block/figure

The blocks and figures are registered in ``hybridrl/report.py`` (``BLOCKS``, ``FIGURES``).
Rewriting the generated blocks and figures of the committed docs is this script's job: it is
the one script that replaces committed files without ``overwrite=true`` (the figures' own
commands carry it).
"""

from __future__ import annotations

import difflib
import os
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Optional

from hybridrl import report
from hybridrl.cli import run_main
from hybridrl.cli.args import key, parse

ROOT = Path(__file__).resolve().parents[1]


def _checkout(v) -> str | None:
    return None if (Path(v) / "docs" / "paper.json").is_file() else \
        "not a hybridrl checkout (no docs/paper.json)"


def _figures(v) -> str | None:
    unknown = sorted(set(v or ()) - set(report.FIGURES))
    return (f"unknown figure {', '.join(unknown)}; allowed: {', '.join(report.FIGURES)}"
            if unknown else None)


@dataclass
class Keys:
    check: bool = key(default=False)  # write nothing; exit 1 if stale
    figures: bool = key(default=False)  # redraw and stamp the figures too
    # the repository whose docs to check or write
    root: str = key(check=_checkout, default=str(ROOT))
    only: Optional[list[str]] = key(check=_figures, null="every figure", default=None,
                                    allowed="with figures=true: a list of registered figures")


def main(argv=None) -> int:
    cfg = parse("report.py", Keys, argv, __doc__)
    if cfg is None:
        return 0
    a = SimpleNamespace(**cfg)
    root = Path(a.root).resolve()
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
        print(f"figure docs/figures/{stem}.png: {why} (python scripts/report.py figures=true "
              f"only=[{stem}])")
    if a.check and (stale or bad):
        print(f"report.py: {stale} doc(s) and {len(bad)} figure(s) differ from their data; "
              "run python scripts/report.py figures=true", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    run_main(lambda: sys.exit(main()))
