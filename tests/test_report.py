"""hybridrl.report / scripts/report.py: the docs' tables and figures are what their committed JSON
gives today (a stale number or figure fails here), and the checks themselves can fail."""

import json
import shutil
from pathlib import Path

import pytest

from hybridrl import report
from scriptload import load_script

ROOT = Path(__file__).resolve().parents[1]


def test_every_generated_block_of_the_docs_is_what_its_json_gives(monkeypatch):
    monkeypatch.chdir(ROOT)  # captions name files relative to the repository
    docs = report.render(ROOT)
    assert {"README.md", "models/README.md", "docs/results.md"} <= set(docs)
    names = {m.group(1) for cur, _ in docs.values() for m in report.MARK.finditer(cur)}
    # every block the registry knows appears in some doc, so none is written for nobody
    assert names == set(report.BLOCKS), set(report.BLOCKS) ^ names
    for rel, (cur, new) in docs.items():
        if cur != new:
            stale = [m.group(1) for m, n in zip(report.MARK.finditer(cur), report.MARK.finditer(new))
                     if m.group(0) != n.group(0)]
            pytest.fail(f"{rel}: blocks {stale} differ from their JSON; run "
                        "python scripts/report.py")


def test_every_registered_figure_is_stamped_with_its_sources():
    assert report.stale_figures(ROOT) == []
    committed = {p.stem for p in (ROOT / "docs" / "figures").iterdir() if p.suffix in (".png", ".gif")}
    assert committed == set(report.FIGURES) | set(report.EXPERIMENT_FIGURES), committed ^ (
        set(report.FIGURES) | set(report.EXPERIMENT_FIGURES))
    for stem, (sources, cmd) in report.FIGURES.items():
        assert all((ROOT / s).is_file() for s in sources), stem
        assert f"docs/figures/{stem}" in cmd or f"docs/figures/{stem}" in " ".join(sources) or \
            stem in cmd, stem


def _copy(tmp_path: Path, rels) -> Path:
    for rel in rels:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    return tmp_path


def test_a_changed_number_makes_its_block_stale(tmp_path, monkeypatch):
    """The check can fail: one episode fewer settled in a model's run summary changes the
    students table and the README's headline."""
    root = _tree(tmp_path)
    monkeypatch.chdir(root)
    assert all(c == n for c, n in report.render(root).values())
    p = root / "models" / "n2_dagger_student.run.json"
    s = json.loads(p.read_text())
    s["evaluation"]["student_seed1000"]["success"]["k"] -= 1
    p.write_text(json.dumps(s))
    stale = {rel for rel, (c, n) in report.render(root).items() if c != n}
    assert {"README.md", "models/README.md", "docs/results.md"} <= stale


def test_unknown_block_is_refused_by_name(tmp_path):
    with pytest.raises(KeyError, match="no_such_table"):
        report.render_text(ROOT, "<!-- report:no_such_table -->\n<!-- /report:no_such_table -->")


def test_a_figure_stamp_follows_its_sources(tmp_path):
    """stamp_png writes the digest; changing a source's bytes makes the figure stale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    src = tmp_path / "data.json"
    src.write_text('{"x": 1}')
    png = tmp_path / "fig.png"
    fig, ax = plt.subplots()
    ax.plot([0, 1])
    fig.savefig(png)
    plt.close(fig)
    assert report.png_stamp(png) is None
    d = report.sources_digest(tmp_path, ["data.json"])
    report.stamp_png(png, d, "cmd")
    assert report.png_stamp(png) == d
    src.write_text('{"x": 2}')
    assert report.sources_digest(tmp_path, ["data.json"]) != d


def _tree(tmp_path: Path) -> Path:
    """A copy of the docs, their JSON and the figures: what scripts/report.py reads."""
    rels = ["README.md", "models/README.md", "docs/results.md"]
    rels += [str(p.relative_to(ROOT)) for p in list((ROOT / "models").glob("*.json"))
             + list((ROOT / "docs").rglob("*.json")) + list((ROOT / "docs" / "figures").glob("*.png"))]
    rels += [s for sources, _ in report.FIGURES.values() for s in sources]
    return _copy(tmp_path, rels)


def test_report_check_exits_1_on_a_stale_doc(tmp_path, capsys):
    """scripts/report.py --check: 0 on a copy of the committed tree, 1 naming the doc once a
    generated block is edited by hand; without --check it writes the block back."""
    rp = load_script("scripts/report.py", "report_script")
    root = _tree(tmp_path)
    assert rp.main(["check=true", f"root={root}"]) == 0
    doc = root / "models" / "README.md"
    text = doc.read_text()
    doc.write_text(text.replace("| `n2_dagger_student` |", "| `n2_dagger_student` (edited) |", 1))
    assert rp.main(["check=true", f"root={root}"]) == 1
    assert "models/README.md" in capsys.readouterr().out
    assert rp.main([f"root={root}"]) == 0
    assert doc.read_text() == text
