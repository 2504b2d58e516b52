"""Files written atomically: the one implementation of the project (run state, checkpoints,
datasets, exports).  A file or directory is written under a private temporary folder beside
its destination, then renamed onto it, so that an interrupted run never leaves a half-written
file behind and ``resume`` can trust what it finds.

* ``atomic_write(path, write)``: ``write(tmp)`` creates ``tmp`` (a file or a directory named
  like ``path``: ``torch.export.save`` names its archive's root folder after the file), then
  ``tmp`` replaces ``path`` (an existing directory is moved aside first and removed after).
* ``write_json(path, obj)``, ``torch_save_atomic(obj, path)``: the two common cases.
* ``write_markdown_section(path, key, text)``: one generated block of a markdown file.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path


def atomic_write(path, write) -> Path:
    """``write(tmp)``, then rename ``tmp`` onto ``path`` (module docstring).  -> path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_dir = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp_dir.mkdir()
    try:
        tmp = tmp_dir / path.name
        write(tmp)
        old = None
        if path.is_dir():  # os.replace cannot replace a non-empty directory
            old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return path


def write_json(path, obj, default=None) -> Path:
    """Write ``obj`` as indented, key-sorted JSON atomically; ``default``: json.dumps's."""
    text = json.dumps(obj, indent=2, sort_keys=True, default=default)
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def torch_save_atomic(obj, path) -> Path:
    """``torch.save(obj, path)`` atomically (read back with ``weights_only=True``)."""
    import torch

    return atomic_write(path, lambda tmp: torch.save(obj, tmp))


def write_markdown_section(path, key: str, text: str, title: str | None = None) -> None:
    """Replace (or append) the block between ``<!-- key:begin -->`` and ``<!-- key:end -->``
    of the markdown file ``path`` (created with ``# title`` if missing), atomically."""
    begin, end = f"<!-- {key}:begin -->", f"<!-- {key}:end -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    old = open(path).read() if os.path.exists(path) else (f"# {title}\n\n" if title else "")
    if begin in old and end in old:
        a, b = old.index(begin), old.index(end) + len(end)
        new = old[:a] + block.rstrip("\n") + old[b:]
    else:
        new = old.rstrip("\n") + ("\n\n" if old.strip() else "") + block
    atomic_write(path, lambda tmp: tmp.write_text(new))
