"""Resumable, parallel collection in shards, and replay-buffer zarr stores (any benchmark).

A run is cut into shards; shard ``s`` is computed by a job function from its own arguments
only (seeded by ``(seed, s)``), so the result does not depend on the number of workers. Each
finished shard is written atomically (a temporary file, then a rename) as ``.npz`` into a
shard directory whose ``manifest.json`` records the run's parameters; a rerun with the same
parameters skips the shards that exist, so a killed run continues where it stopped.

:func:`write_replay_store` writes diffusion_policy's replay-buffer layout: per-step arrays
under ``data/`` concatenated over episodes, ``meta/episode_ends`` (exclusive cumulative
ends) and any per-episode arrays under ``meta/``; written beside the target and renamed.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "STORE_MARKER",
    "check_store_target",
    "commit_store",
    "is_store",
    "load_shard",
    "open_store_tmp",
    "read_replay_store",
    "remove_shards",
    "remove_store",
    "run_shards",
    "shard_path",
    "write_atomic_npz",
    "write_replay_store",
]

# Every store this project writes holds this file (JSON: the store's format); ``--overwrite``
# deletes a directory only when it is such a store, never one the tool did not make.
STORE_MARKER = ".ldmg-store"
# Stores written before the marker existed, recognised by their zarr attributes: the
# CubeTouch store's "format", or CALVIN play data's "params" / "skills" / "outcomes".
_OLD_FORMATS = ("ldmg-cubes",)
_OLD_CALVIN_KEYS = ("params", "skills", "outcomes")


def _zarr_attrs(path: Path) -> dict:
    try:
        meta = json.loads((path / "zarr.json").read_text())
    except (OSError, ValueError, RecursionError):
        return {}
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    return attrs if isinstance(attrs, dict) else {}


def is_store(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a store this project wrote: a directory holding
    :data:`STORE_MARKER`, or (written before the marker) a zarr group whose attributes are a
    CubeTouch store's or CALVIN play data's."""
    path = Path(path)
    if not path.is_dir() or path.is_symlink():
        return False
    if (path / STORE_MARKER).is_file():
        return True
    attrs = _zarr_attrs(path)
    if attrs.get("format") in _OLD_FORMATS:
        return True
    return all(k in attrs for k in _OLD_CALVIN_KEYS) and isinstance(attrs.get("params"), dict)


def _is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and not any(path.iterdir())


def _is_partial_store(path: Path) -> bool:
    """A ``PATH.tmp`` this project began: empty, marked, or zarr's root metadata only
    (killed between creating the group and writing the marker)."""
    if not path.is_dir() or path.is_symlink():
        return False
    names = {p.name for p in path.iterdir()}
    return STORE_MARKER in names or names <= {"zarr.json"}


def _is_shard_dir(path: Path) -> bool:
    if not path.is_dir() or path.is_symlink():
        return False
    names = [p.name for p in path.iterdir()]
    return "manifest.json" in names or not names


def check_store_target(
    out: str | os.PathLike[str], overwrite: bool = False, flag: str = "--out"
) -> None:
    """Raise a one-line ValueError naming ``flag`` unless a store can be written at ``out``
    (before any work): ``out`` is not a file, and if it is a directory it is a store of this
    project (replaced only with ``overwrite``) or empty; ``OUT.tmp`` and ``OUT.shards`` are
    absent or this project's."""
    out = Path(out)
    if not str(out).strip():
        raise ValueError(f"{flag}: expected a path, got an empty string")
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"{flag}: {out} exists and is not a directory; give a store path")
    if out.is_dir() and not is_store(out) and not _is_empty_dir(out):
        raise ValueError(
            f"{flag}: {out} is a directory this tool did not write (no {STORE_MARKER} "
            f"marker); not touching it{' (even with --overwrite)' if overwrite else ''}: "
            "choose another path"
        )
    for side, ours in ((_tmp_of(out), _is_partial_store), (_shards_of(out), _is_shard_dir)):
        if side.is_symlink() or (side.exists() and not ours(side)):
            raise ValueError(
                f"{flag}: {side} exists and is not this tool's (it would be used for "
                f"{out}'s partial output); move it away or choose another path"
            )
    parent = Path(os.path.abspath(out)).parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag}: cannot write {out}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag}: cannot write {out}: {parent} is not writable")


def _tmp_of(path: str | os.PathLike[str]) -> Path:
    return Path(os.fspath(path).rstrip("/") + ".tmp")


def _shards_of(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    return p.with_name(p.name + ".shards")


def remove_store(path: str | os.PathLike[str]) -> None:
    """Delete the store at ``path`` (nothing if absent); a directory that is not a store of
    this project (:func:`is_store`) and not empty raises ValueError and is left alone."""
    path = Path(path)
    if not path.exists() and not path.is_symlink():
        return
    if not (is_store(path) or _is_empty_dir(path)):
        raise ValueError(f"{path} is not a store written by ldmg (no {STORE_MARKER}); not deleted")
    shutil.rmtree(path)


def remove_shards(shard_dir: str | os.PathLike[str]) -> None:
    """Delete a shard directory's own files (``manifest.json``, ``shard_*.npz`` and their
    temporary files), then the directory if nothing else is left in it."""
    shard_dir = Path(shard_dir)
    if not shard_dir.is_dir():
        return
    for p in shard_dir.iterdir():
        n = p.name
        ours = n == "manifest.json" or (n.startswith("shard_") and n.endswith(".npz"))
        ours = ours or (n.startswith(".shard_") and n.endswith(".tmp"))
        if ours and p.is_file():
            p.unlink()
    with contextlib.suppress(OSError):  # something else is in it: leave it
        shard_dir.rmdir()


def open_store_tmp(path: str | os.PathLike[str], marker: dict[str, Any]) -> tuple[str, Any]:
    """Begin writing a store at ``path``: a fresh zarr v3 group at ``PATH.tmp`` (a partial
    one of an earlier run is replaced; anything else there raises ValueError) holding
    :data:`STORE_MARKER` with ``marker``. Returns (the temporary path, the root group);
    :func:`commit_store` renames it into place."""
    import zarr

    tmp = _tmp_of(path)
    if tmp.exists() or tmp.is_symlink():
        if not _is_partial_store(tmp):
            raise ValueError(f"{tmp} exists and is not a partial store of ldmg; not deleted")
        shutil.rmtree(tmp)
    root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    (tmp / STORE_MARKER).write_text(json.dumps({"written_by": "ldmg", **marker}) + "\n")
    return str(tmp), root


def commit_store(tmp: str | os.PathLike[str], path: str | os.PathLike[str]) -> None:
    """Replace the store at ``path`` (if any: it must be one, :func:`remove_store`) with the
    finished temporary store ``tmp``."""
    remove_store(path)
    os.replace(tmp, path)


def shard_path(shard_dir: Path, s: int) -> Path:
    """The file of shard ``s``."""
    return Path(shard_dir) / f"shard_{s:05d}.npz"


def write_atomic_npz(path: Path, arrays: dict[str, Any]) -> None:
    """Write ``arrays`` to ``path`` as .npz so that ``path`` is absent or complete."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(buf.getbuffer())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_shard(path: Path) -> dict[str, np.ndarray] | None:
    """A shard's arrays, or None when it is missing or damaged (it is then recollected)."""
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception:
        return None


def read_manifest(path: Path) -> dict[str, Any]:
    """A shard directory's ``manifest.json`` (a JSON object), else a one-line ValueError
    naming it."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError) as e:
        raise ValueError(
            f"{path}: unreadable shard manifest ({type(e).__name__}); delete it"
        ) from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a shard manifest must be a JSON object; delete it")
    return data


def _run_one(job: tuple[Callable[..., dict], tuple, str, int]) -> int:
    fn, args, shard_dir, s = job
    write_atomic_npz(shard_path(Path(shard_dir), s), fn(*args))
    return s


def run_shards(
    fn: Callable[..., dict[str, Any]],
    args: Sequence[tuple],
    shard_dir: Path,
    params: dict[str, Any],
    workers: int = 1,
    on_done: Callable[[int], None] | None = None,
) -> list[dict[str, np.ndarray]]:
    """Compute shard ``s`` as ``fn(*args[s])`` (a picklable top-level function) for every
    shard not yet in ``shard_dir``, in ``workers`` spawned processes, and return all shards'
    arrays in order. ``params`` (JSON) must equal the manifest of an existing ``shard_dir``
    (else ValueError). ``on_done(s)`` is called as each new shard finishes."""
    shard_dir = Path(shard_dir)
    if shard_dir.exists() and not _is_shard_dir(shard_dir):
        raise ValueError(f"{shard_dir} exists and is not a shard directory (no manifest.json)")
    shard_dir.mkdir(parents=True, exist_ok=True)
    manifest = shard_dir / "manifest.json"
    if manifest.exists():
        old = read_manifest(manifest)
        if old != json.loads(json.dumps(params)):
            raise ValueError(
                f"{shard_dir} holds shards of another run ({old}); delete it or rerun with the "
                "same arguments"
            )
    else:
        manifest.write_text(json.dumps(params) + "\n")
    todo = [
        (fn, tuple(a), str(shard_dir), s)
        for s, a in enumerate(args)
        if load_shard(shard_path(shard_dir, s)) is None
    ]
    if workers <= 1 or len(todo) <= 1:
        for job in todo:
            s = _run_one(job)
            if on_done:
                on_done(s)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(processes=int(workers)) as pool:
            for s in pool.imap_unordered(_run_one, todo):
                if on_done:
                    on_done(s)
    parts = []
    for s in range(len(args)):
        part = load_shard(shard_path(shard_dir, s))
        if part is None:
            raise RuntimeError(f"shard {s} is missing or damaged; rerun to recollect it")
        parts.append(part)
    return parts


def write_replay_store(
    path: str | os.PathLike[str],
    data: dict[str, np.ndarray],
    episode_ends: np.ndarray,
    meta: dict[str, np.ndarray] | None = None,
    attrs: dict[str, Any] | None = None,
    chunk_steps: int = 1 << 16,
) -> None:
    """Write a replay-buffer zarr store (see the module doc): ``data[k]`` (steps, ...) as
    float32, ``meta/episode_ends`` int64 and ``meta`` arrays as given, Blosc-zstd compressed.
    Written to ``PATH.tmp`` and renamed, so ``path`` is absent, the old store or complete."""
    from zarr.codecs import BloscCodec

    path = os.fspath(path)
    ends = np.asarray(episode_ends, np.int64)
    n_steps = int(ends[-1]) if len(ends) else 0
    for k, v in data.items():
        if len(v) != n_steps:
            raise ValueError(f"data[{k!r}]: expected {n_steps} steps, got {len(v)}")
    marker = {"format": str((attrs or {}).get("format", "replay-buffer"))}
    tmp, root = open_store_tmp(path, marker)
    comp = BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")
    g = root.create_group("data")
    for k, v in data.items():
        v = np.asarray(v, np.float32)
        g.create_array(
            k, data=v, chunks=(max(1, min(chunk_steps, n_steps)), *v.shape[1:]), compressors=comp
        )
    m = root.create_group("meta")
    m.create_array("episode_ends", data=ends, chunks=(max(1, len(ends)),))
    for k, v in (meta or {}).items():
        v = np.asarray(v)
        m.create_array(k, data=v, chunks=(max(1, len(v)), *v.shape[1:]))
    root.attrs.update(attrs or {})
    commit_store(tmp, path)


def read_replay_store(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A store of :func:`write_replay_store` in memory: ``data`` and ``meta`` dicts of arrays
    and ``attrs``."""
    import zarr

    root = zarr.open_group(os.fspath(path), mode="r")
    data, meta = (
        zarr.open_group(root.store, path="data", mode="r"),
        zarr.open_group(root.store, path="meta", mode="r"),
    )
    return {
        "data": {k: np.asarray(a[:]) for k, a in data.arrays()},
        "meta": {k: np.asarray(a[:]) for k, a in meta.arrays()},
        "attrs": dict(root.attrs),
    }
