"""Give the sidecars of models exported before the provenance stamp (2026-12-22) the provenance
that can still be known, marked as such: the commit that committed the ONNX file's bytes (git
log), and the versions the ONNX file itself records (its producer: the torch that exported it;
its IR version and opset).  Files whose sidecar already has ``provenance`` are left alone.

    python scripts/backfill_provenance.py            # models/*.json
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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


def main() -> int:
    done = 0
    for side in sorted((ROOT / "models").glob("*.json")):
        if side.name.endswith(".run.json"):
            continue
        meta = json.loads(side.read_text())
        onnx_path = side.with_suffix(".onnx")
        if "provenance" in meta or not onnx_path.is_file():
            continue
        meta["provenance"] = known_provenance(onnx_path)
        side.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
        print(f"{side.relative_to(ROOT)}: provenance from {meta['provenance']['git_commit'][:10]}")
        done += 1
    print(f"{done} sidecar(s) given their known provenance")
    return 0


if __name__ == "__main__":
    sys.exit(main())
