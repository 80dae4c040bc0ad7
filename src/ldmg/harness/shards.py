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

import io
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "load_shard",
    "read_replay_store",
    "run_shards",
    "shard_path",
    "write_atomic_npz",
    "write_replay_store",
]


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
    shard_dir.mkdir(parents=True, exist_ok=True)
    manifest = shard_dir / "manifest.json"
    if manifest.exists():
        old = json.loads(manifest.read_text())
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
    import zarr
    from zarr.codecs import BloscCodec

    path = os.fspath(path)
    ends = np.asarray(episode_ends, np.int64)
    n_steps = int(ends[-1]) if len(ends) else 0
    for k, v in data.items():
        if len(v) != n_steps:
            raise ValueError(f"data[{k!r}]: expected {n_steps} steps, got {len(v)}")
    tmp = path.rstrip("/") + ".tmp"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    comp = BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")
    root = zarr.open_group(tmp, mode="w", zarr_format=3)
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
    if os.path.exists(path):
        shutil.rmtree(path)
    os.replace(tmp, path)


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
