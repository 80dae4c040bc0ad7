"""The resumable, shardable cell runner (benchmark-agnostic).

A study is a list of cells, each with a unique ``key`` and a JSON-able ``spec``. Every
finished cell is written to ``OUT/cells/KEY.json`` (atomically) as soon as it is done, so a
killed run resumes where it stopped; shard ``I/N`` runs every N-th cell from the I-th, so N
processes (or machines sharing OUT) split the work; whoever finds every cell done can
assemble the table. The cells run through an executor (:mod:`ldmg.harness.executors`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ldmg.harness.executors import Executor, LocalExecutor
from ldmg.harness.results import environment_info


@dataclass(frozen=True)
class Cell:
    """One cell: a unique key (file name) and the JSON-able spec its runner needs."""

    key: str
    spec: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.=+-]+", self.key):
            raise ValueError(f"cell key must match [A-Za-z0-9_.=+-]+, got {self.key!r}")


def parse_shard(text: str) -> tuple[int, int]:
    """ "I/N" -> (I, N) with 0 <= I < N (ValueError naming the format otherwise)."""
    m = re.fullmatch(r"(\d+)/(\d+)", text.strip())
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)):
        raise ValueError(f"shard must be I/N with 0 <= I < N, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def cell_path(out: Path, key: str) -> Path:
    return Path(out) / "cells" / f"{key}.json"


def _write_atomic(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def finished(out: Path, cell: Cell, same: Callable[[dict, Cell], bool] | None = None) -> bool:
    """Whether ``cell``'s file exists and (if ``same`` is given) holds the same cell."""
    path = cell_path(out, cell.key)
    if not path.exists():
        return False
    return same is None or same(json.loads(path.read_text()), cell)


class WithEnvironment:
    """``run`` whose result also records, under "environment", where it ran
    (:func:`ldmg.harness.results.environment_info` in the worker's process), unless the
    result already has one. Picklable when ``run`` is."""

    def __init__(self, run: Callable[[dict[str, Any]], dict[str, Any]]) -> None:
        self.run = run

    def __call__(self, spec: dict[str, Any]) -> dict[str, Any]:
        result = self.run(spec)
        if isinstance(result, dict) and "environment" not in result:
            result = {**result, "environment": environment_info()}
        return result


def run_cells(
    cells: Sequence[Cell],
    run: Callable[[dict[str, Any]], dict[str, Any]],
    out: Path,
    *,
    shard: tuple[int, int] = (0, 1),
    same: Callable[[dict, Cell], bool] | None = None,
    executor: Executor | None = None,
    assemble_only: bool = False,
    on_done: Callable[[Cell, dict], None] | None = None,
) -> tuple[list[dict], bool]:
    """Run this shard's unfinished cells, then collect every finished one.

    run(spec) -> the cell's dict (written as it is). same(existing_dict, cell): whether a
    file on disk is this cell (e.g. same runs and seed); a file that is not is rerun.
    Returns (the finished cells' dicts in ``cells`` order, whether all are finished).
    """
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise ValueError("cell keys must be unique")
    i, n = shard
    mine = [] if assemble_only else list(cells)[i::n]
    todo = [c for c in mine if not finished(out, c, same)]
    executor = executor or LocalExecutor()
    for cell, result in executor.map(WithEnvironment(run), todo, keys=[c.key for c in todo]):
        _write_atomic(cell_path(out, cell.key), result)
        if on_done is not None:
            on_done(cell, result)
    done = [json.loads(cell_path(out, c.key).read_text()) for c in cells if finished(out, c)]
    return done, len(done) == len(cells)
