"""Every committed export's sidecar says what made it (issue 24): the git commit and versions,
either stamped at export (``hybridrl.sysinfo.provenance``) or, for files exported before the
stamp, what git and the ONNX file still record (``scripts/backfill_provenance.py``)."""

import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIDECARS = sorted(p for p in (ROOT / "models").glob("*.json") if not p.name.endswith(".run.json"))


@pytest.mark.parametrize("side", SIDECARS, ids=lambda p: p.name)
def test_sidecar_names_a_commit_of_this_repository_and_versions(side):
    prov = json.loads(side.read_text())["provenance"]
    assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"]), prov
    # the commit exists here (a made-up hash fails)
    r = subprocess.run(["git", "cat-file", "-t", prov["git_commit"]], cwd=ROOT,
                       capture_output=True, text=True)
    if r.returncode != 0 and "not a git repository" in r.stderr:
        pytest.skip("not a git checkout")
    assert r.stdout.strip() == "commit", prov["git_commit"]
    v = prov["versions"]
    if prov.get("recorded_at_export", True):
        assert v["torch"] and v["onnx"] and v["onnxruntime"], v
    else:
        assert v["producer"].startswith("pytorch ") and v["opset"], v


def test_the_backfill_reads_the_producer_of_the_file(tmp_path):
    """What the backfill records is read from the file, not typed in."""
    import onnx

    from scriptload import load_script

    bp = load_script("scripts/backfill_provenance.py", "backfill_provenance")
    onnx_file = ROOT / "models" / "n2_dagger_student.onnx"
    got = bp.known_provenance(onnx_file)
    m = onnx.load(str(onnx_file), load_external_data=False)
    assert got["versions"]["producer"] == f"{m.producer_name} {m.producer_version}"
    assert got["recorded_at_export"] is False
