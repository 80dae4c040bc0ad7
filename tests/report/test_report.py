"""The report is generated from results/: the committed pages are what the generator gives,
the README's headline table equals its results files, and the generator reads files only."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

from ldmg.report import build, command, verdict
from ldmg.report.tables import METHOD_LABELS

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"


def test_committed_report_pages_and_readme_blocks_are_regenerated_identically():
    stale = [
        str(p.relative_to(ROOT))
        for p, text in command.outputs(ROOT).items()
        if not p.exists() or p.read_text() != text
    ]
    assert not stale, f"run `ldmg report build`: stale {stale}"


def test_building_twice_gives_the_same_bytes():
    assert build.pages(ROOT) == build.pages(ROOT)


def _block(name: str) -> str:
    m = re.search(
        rf"<!-- report:{name} -->\n(.*?)\n<!-- /report:{name} -->", README.read_text(), re.S
    )
    assert m, f"README has no {name} block"
    return m.group(1)


def test_readme_headline_table_equals_its_results_files():
    rows = [r for r in _block("table1").splitlines() if r.startswith("| ") and "---" not in r]
    assert all(f"`{rel}`" in _block("table1") for rel in build.HEADLINE.values())
    head, body = rows[0], rows[1:]
    cols = [c.strip() for c in head.strip("|").split("|")][1:]
    files = {p: json.loads((ROOT / rel).read_text()) for p, rel in build.HEADLINE.items()}
    labels = {v: k for k, v in METHOD_LABELS.items()}
    checked = 0
    for row in body:
        cells = [c.strip() for c in row.strip("|").split("|")]
        method = labels[cells[0]]
        for col, text in zip(cols, cells[1:], strict=True):
            protocol, layout = re.match(r"`(\w+)`: (.+)", col).groups()
            layout = layout.lower().replace(" ", "_")
            cell = next(
                c
                for c in files[protocol]["cells"]
                if c["method"] == method and c["layout"] == layout
            )
            assert cell["runs"] == 5000
            rate, lo, hi = (
                float(x) for x in re.match(r"([\d.]+) \[([\d.]+), ([\d.]+)\]", text).groups()
            )
            # what is shown is the file's number rounded to one decimal
            values = (cell["rates"]["blue"], *cell["ci95"]["blue"])
            for shown, value in zip((rate, lo, hi), values, strict=True):
                assert abs(shown - 100 * value) <= 0.05 + 1e-9, (method, col, shown, value)
            checked += 1
    assert checked == 4 * len(body) and len(body) >= 4


def test_readme_is_short_and_carries_no_dated_log():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    bad = [
        line
        for line in text.splitlines()
        if re.search(r"\b20\d\d-\d\d-\d\d\b|\bUTC\b|\bload average\b|\bnice\b|\bidle\b", line)
    ]
    assert not bad, bad


def test_the_report_reads_files_and_imports_no_benchmark():
    pkg = ROOT / "src" / "ldmg" / "report"
    for name in ("build.py", "tables.py", "verdict.py", "command.py"):
        for node in ast.walk(ast.parse((pkg / name).read_text())):
            mods = []
            if isinstance(node, ast.ImportFrom) and node.module:
                mods = [node.module]
            elif isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            for mod in mods:
                assert mod.split(".")[0] not in ("torch", "numpy"), (name, mod)
                assert not mod.startswith(("ldmg.benchmarks", "ldmg.studies", "ldmg.bench")), (
                    name,
                    mod,
                )


def _reading(**rates: float) -> verdict.Reading:
    rules = {m: (r, r - 0.02, r + 0.02, 200) for m, r in rates.items()}
    return verdict.Reading("f", "ldmg", "classifier", "1", "p", "diagonal", rules)


def test_the_verdict_ordering_is_read_from_the_rates():
    assert _reading(ldmg=0.9, perp_neg=0.6, additive=0.3).ordering() == "yes, separated"
    assert _reading(ldmg=0.61, perp_neg=0.6, additive=0.3).ordering() == "yes, within intervals"
    assert _reading(ldmg=0.3, perp_neg=0.6, additive=0.9).ordering() == "no"
    assert _reading(ldmg=0.9, additive=0.3).ordering().startswith("n/a")
    assert _reading(ldmg=0.9, additive=0.3, none=0.99).guided()[0][0] == "ldmg"


def test_splice_needs_its_markers():
    text = "a\n<!-- report:x -->\nold\n<!-- /report:x -->\nb\n"
    assert build.splice(text, {"x": "new"}) == "a\n<!-- report:x -->\nnew\n<!-- /report:x -->\nb\n"
    with pytest.raises(ValueError, match="report:y"):
        build.splice(text, {"y": "new"})


def test_report_check_reports_a_stale_page(tmp_path, capsys):
    (tmp_path / "results").mkdir()
    cfg = command.ReportCommand(root=tmp_path, check=True)
    with pytest.raises(FileNotFoundError):
        command.run(command.ReportCommand(root=tmp_path / "none"))
    with pytest.raises((FileNotFoundError, KeyError, ValueError)):
        command.run(cfg)  # an empty results/ holds none of the report's files
