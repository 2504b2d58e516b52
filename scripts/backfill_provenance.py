"""Give the sidecars of models exported before the provenance stamp (2026-12-22) the provenance
that can still be known, marked as such: the commit that committed the ONNX file's bytes (git
log), and the versions the ONNX file itself records (its producer: the torch that exported it;
its IR version and opset).  Files whose sidecar already has ``provenance`` are left alone.

    python scripts/backfill_provenance.py overwrite=true   # models/*.json

The sidecars are committed files: they are rewritten only with ``overwrite=true`` (without it,
the script names the sidecars it would change and exits 2).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from hybridrl.cli import run_main
from hybridrl.cli.args import key, parse
from hybridrl.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def known_provenance(onnx_path: Path) -> dict:
    import onnx

    m = onnx.load(str(onnx_path), load_external_data=False)
    rel = str(onnx_path.relative_to(ROOT))
    log = subprocess.run(["git", "log", "-1", "--format=%H %cI", "--", rel], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout.split()
    if not log:
        raise SystemExit(f"backfill_provenance.py: {rel} is not committed; export it again instead")
    return {"recorded_at_export": False, "git_commit": log[0], "committed": log[1],
            "versions": {"producer": f"{m.producer_name} {m.producer_version}",
                         "onnx_ir_version": m.ir_version,
                         "opset": {o.domain or "ai.onnx": o.version for o in m.opset_import}},
            "note": "exported before sidecars recorded provenance: git_commit is the commit that "
                    "committed this .onnx file's bytes (not the tree it was exported from); the "
                    "versions are those the ONNX file records (its producer is the exporting "
                    "torch); Python, numpy, ONNX Runtime and the CPU were not recorded"}


def todo() -> list:
    """The sidecars without ``provenance`` whose .onnx file is there."""
    out = []
    for side in sorted((ROOT / "models").glob("*.json")):
        if side.name.endswith(".run.json"):
            continue
        if "provenance" not in json.loads(side.read_text()) and side.with_suffix(".onnx").is_file():
            out.append(side)
    return out


@dataclass
class Keys:
    overwrite: bool = key(default=False)  # true: rewrite the (committed) sidecars


def _check(cfg: dict) -> None:
    sides = todo()
    if sides and not cfg["overwrite"]:
        raise ConfigError(f"overwrite=false: would rewrite the committed "
                          f"{', '.join(str(s.relative_to(ROOT)) for s in sides)}; allowed: "
                          "overwrite=true")


def main(argv=None) -> int:
    if parse("backfill_provenance.py", Keys, argv, __doc__, _check) is None:
        return 0
    done = 0
    for side in todo():
        meta = json.loads(side.read_text())
        onnx_path = side.with_suffix(".onnx")
        meta["provenance"] = known_provenance(onnx_path)
        side.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        print(f"{side.relative_to(ROOT)}: provenance from {meta['provenance']['git_commit'][:10]}")
        done += 1
    print(f"{done} sidecar(s) given their known provenance")
    return 0


if __name__ == "__main__":
    run_main(lambda: sys.exit(main()))
