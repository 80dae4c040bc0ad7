"""The benchmark-agnostic harness: the resumable sharded cell runner, outcome statistics."""

from __future__ import annotations

import json

import pytest

from ldmg.harness.cells import Cell, cell_path, parse_shard, run_cells
from ldmg.harness.results import outcome_stats


def _runner(calls):
    def run(spec):
        calls.append(spec["x"])
        return {"x": spec["x"], "runs": spec.get("runs", 1)}

    return run


def test_run_cells_resumes_shards_and_reruns_mismatched_files(tmp_path):
    cells = [Cell(f"c{i}", {"x": i}) for i in range(5)]
    calls: list[int] = []
    done, complete = run_cells(cells, _runner(calls), tmp_path, shard=(1, 2))
    assert calls == [1, 3] and not complete and [d["x"] for d in done] == [1, 3]
    done, complete = run_cells(cells, _runner(calls), tmp_path, shard=(0, 2))
    assert calls == [1, 3, 0, 2, 4] and complete and [d["x"] for d in done] == [0, 1, 2, 3, 4]
    # Finished cells are skipped; a file that is not the same cell is rerun.
    cell_path(tmp_path, "c2").write_text(json.dumps({"x": 2, "runs": 7}))
    run_cells(cells, _runner(calls), tmp_path, same=lambda d, c: d["runs"] == 1)
    assert calls == [1, 3, 0, 2, 4, 2]
    # assemble_only runs nothing.
    cell_path(tmp_path, "c4").unlink()
    done, complete = run_cells(cells, _runner(calls), tmp_path, assemble_only=True)
    assert calls == [1, 3, 0, 2, 4, 2] and not complete and len(done) == 4


def test_cells_validate_keys_and_shards(tmp_path):
    with pytest.raises(ValueError, match="cell key"):
        Cell("a/b")
    with pytest.raises(ValueError, match="unique"):
        run_cells([Cell("a"), Cell("a")], _runner([]), tmp_path)
    assert parse_shard("1/3") == (1, 3)
    for bad in ("3/3", "x", "1/0", "-1/2"):
        with pytest.raises(ValueError, match="I/N"):
            parse_shard(bad)


def test_outcome_stats_report_shares_of_all_runs_and_of_touching_runs():
    s = outcome_stats({"a": 3, "b": 1, "none": 4}, 8)
    assert s["rates"] == {"a": 3 / 8, "b": 1 / 8, "none": 0.5}
    assert s["touching"] == 4 and s["rates_touching"] == {"a": 0.75, "b": 0.25}
    lo, hi = s["ci95_touching"]["a"]
    assert lo < 0.75 < hi
    empty = outcome_stats({"a": 0, "none": 2}, 2)
    assert empty["rates_touching"] == {"a": 0.0} and empty["ci95_touching"]["a"] == [0.0, 1.0]
