"""The resumable, shardable cell runner (benchmark-agnostic).

A study is a list of cells, each with a unique ``key`` and a ``spec``: a JSON-able dict run
by the caller's function, or a :class:`CellSpec` (a frozen dataclass that runs itself and
says what decides its outcome, :meth:`CellSpec.identity`). Every finished cell is written to
``OUT/cells/KEY.json`` (atomically) as soon as it is done, so a killed run resumes where it
stopped; a file whose recorded identity is not the cell's (another layout content, other
checkpoints' sha256, other settings, an older protocol) is stale and is rerun, never
reused. Shard ``I/N`` runs every N-th cell from the I-th, so N processes (or machines
sharing OUT) split the work; whoever finds every cell done can assemble the table. The
cells run through an executor (:mod:`ldmg.harness.executors`).
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ldmg.harness.executors import Executor, LocalExecutor
from ldmg.harness.results import environment_info

# A cell result's arrays (trajectories, diagnostics) travel under this key and are written
# beside the cell's JSON as KEY.npz (before it, so a JSON file means both are complete).
ARRAYS = "_arrays"


@runtime_checkable
class CellSpec(Protocol):
    """A typed cell spec: ``run()`` computes the cell (in a worker: picklable), and
    ``identity()`` is the JSON of everything that decides its outcome (recorded in the cell
    file; a file with another identity is stale)."""

    def run(self) -> dict[str, Any]: ...

    def identity(self) -> dict[str, Any]: ...


def content_sha256(data: Any) -> str:
    """The sha256 of ``data``'s canonical JSON (sorted keys): a content hash of a layout,
    settings or any JSON-able description."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class Cell:
    """One cell: a unique key (file name) and its spec (a JSON-able dict for the caller's
    runner, or a :class:`CellSpec`)."""

    key: str
    spec: Any = field(default_factory=dict)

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


def arrays_path(out: Path, key: str) -> Path:
    return Path(out) / "cells" / f"{key}.npz"


def identity_of(cell: Cell) -> dict[str, Any] | None:
    """The JSON identity of a cell with a :class:`CellSpec` (None for a dict spec)."""
    if isinstance(cell.spec, CellSpec):
        return json.loads(json.dumps(cell.spec.identity(), default=str))
    return None


def read_cell(out: Path, key: str) -> dict | None:
    """A cell file's dict, or None when it is missing or damaged (then it is rerun)."""
    try:
        d = json.loads(cell_path(out, key).read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return d if isinstance(d, dict) else None


def stale_reason(d: dict, cell: Cell) -> str | None:
    """Why a cell file ``d`` is not ``cell`` (the identity fields that differ), or None."""
    want = identity_of(cell)
    if want is None:
        return None
    have = d.get("identity")
    if not isinstance(have, dict):
        return "it records no identity (written by an older version)"
    diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
    return f"its {', '.join(diff)} differ" if diff else None


def finished(out: Path, cell: Cell, same: Callable[[dict, Cell], bool] | None = None) -> bool:
    """Whether ``cell``'s file exists, is readable and holds the same cell: its recorded
    identity is the spec's (a :class:`CellSpec`) and ``same`` (if given) agrees."""
    d = read_cell(out, cell.key)
    if d is None:
        return False
    if stale_reason(d, cell) is not None:
        return False
    if (
        isinstance(cell.spec, CellSpec)
        and d.get("has_arrays")
        and not arrays_path(out, cell.key).is_file()
    ):
        return False
    return same is None or same(d, cell)


def load_arrays(out: Path, key: str) -> dict[str, np.ndarray]:
    """The arrays written beside a cell's file (empty when it has none)."""
    path = arrays_path(out, key)
    if not path.is_file():
        return {}
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def run_spec(spec: CellSpec) -> dict[str, Any]:
    """What an executor's worker runs for a typed cell spec: ``spec.run()``."""
    return spec.run()


class WithEnvironment:
    """``run`` whose result also records, under "environment", where it ran
    (:func:`ldmg.harness.results.environment_info` in the worker's process), unless the
    result already has one. Picklable when ``run`` is."""

    def __init__(self, run: Callable[[Any], dict[str, Any]]) -> None:
        self.run = run

    def __call__(self, spec: Any) -> dict[str, Any]:
        result = self.run(spec)
        if isinstance(result, dict) and "environment" not in result:
            result = {**result, "environment": environment_info()}
        return result


def run_cells(
    cells: Sequence[Cell],
    run: Callable[[Any], dict[str, Any]] | None,
    out: Path,
    *,
    shard: tuple[int, int] = (0, 1),
    same: Callable[[dict, Cell], bool] | None = None,
    executor: Executor | None = None,
    assemble_only: bool = False,
    on_done: Callable[[Cell, dict], None] | None = None,
) -> tuple[list[dict], bool]:
    """Run this shard's unfinished cells, then collect every finished one.

    run(spec) -> the cell's dict (written as it is, with the spec's identity under
    "identity"; arrays under :data:`ARRAYS` go to KEY.npz); None: :func:`run_spec` (typed
    specs run themselves). same(existing_dict, cell): whether a file on disk is this cell
    beyond its identity; a file that is not (or is stale, :func:`stale_reason`) is rerun,
    and said so on stderr. Returns (the finished cells' dicts in ``cells`` order, whether
    all are finished).
    """
    keys = [c.key for c in cells]
    if len(set(keys)) != len(keys):
        raise ValueError("cell keys must be unique")
    i, n = shard
    mine = [] if assemble_only else list(cells)[i::n]
    todo = []
    for c in mine:
        if finished(out, c, same):
            continue
        d = read_cell(out, c.key)
        why = stale_reason(d, c) if d is not None else None
        if why is not None:
            print(f"cell {c.key}: the file on disk is stale ({why}); rerunning", file=sys.stderr)
        todo.append(c)
    executor = executor or LocalExecutor()
    by_key = {c.key: c for c in todo}
    fn = WithEnvironment(run or run_spec)
    for cell, result in executor.map(fn, todo, keys=[c.key for c in todo]):
        result = dict(result)
        arrays = result.pop(ARRAYS, None)
        ident = identity_of(by_key[cell.key])
        if ident is not None:
            result["identity"] = ident
        if arrays:
            write_atomic_npz(arrays_path(out, cell.key), arrays)
            result["has_arrays"] = True
        _write_atomic(cell_path(out, cell.key), result)
        if on_done is not None:
            on_done(cell, result)
    done = [read_cell(out, c.key) for c in cells if finished(out, c, same)]
    return [d for d in done if d is not None], len(done) == len(cells)


def write_atomic_npz(path: Path, arrays: dict[str, Any]) -> None:
    """Write ``arrays`` as .npz so that ``path`` is absent or complete."""
    import io
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(buf.getbuffer())
    os.replace(tmp, path)
