"""``ldmg cubes collect``: scripted CubeTouch demonstrations into a zarr store.

The run is cut into shards of ``--shard-size`` episodes (default 500 = 125 layouts). Shard
``s`` draws everything from ``numpy.random.SeedSequence([seed, s])``, so the data depend on
the seed, the shard size and the protocol only, never on the number of workers. Under the
``ldmg`` protocol (the default) each layout drawn from the ``random`` distribution is
demonstrated toward all four cubes (one kept demo per cube, labels 0..3, up to 10 tries per
cube); a layout where some cube fails 10 times is dropped with all its demos and a new one
drawn. ``--protocol dynaguide`` uses DynaGuide's expert, contact rule and schedule (see
:mod:`ldmg.benchmarks.cubetouch.data.protocol`); the protocol is recorded in the store's ``attrs["protocol"]``.
Workers write each finished shard atomically (a temporary file, then a rename) into
``OUT.shards/``; a rerun skips the shards that exist, so a killed run continues where it
stopped and never keeps half an episode. Once every shard exists they are assembled into the
zarr store at ``--out`` (written beside it, then renamed) and a picture of some
demonstrations is written next to it (``OUT`` minus ``.zarr`` plus ``.paths.png``).
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np

from ldmg.benchmarks.cubetouch.data.collect_pymunk import collect_shard, work
from ldmg.benchmarks.cubetouch.data.protocol import PROTOCOLS, ProtocolConfig, get_protocol
from ldmg.benchmarks.cubetouch.data.store import FORMAT_VERSION, STEP_KEYS, write_store
from ldmg.harness.cli import parse_with_config
from ldmg.harness.shards import (
    check_store_target,
    load_shard,
    read_manifest,
    remove_shards,
    shard_path,
)

__all__ = [
    "FORMAT_VERSION",
    "CollectCommand",
    "collect",
    "collect_shard",
    "main",
    "parse",
    "shard_sizes",
]

BACKENDS = ("pymunk", "vector")
MAX_EPISODES = 10_000_000  # 100x the shipped data set (about 35 GB in memory at assembly)


def shard_sizes(episodes: int, shard_size: int) -> list[int]:
    """Episodes per shard: full shards of ``shard_size`` and one smaller last shard."""
    if episodes <= 0 or episodes % 4:
        raise ValueError(f"--episodes: must be a positive multiple of 4, got {episodes}")
    if shard_size <= 0 or shard_size % 4:
        raise ValueError(f"--shard-size: must be a positive multiple of 4, got {shard_size}")
    full, rest = divmod(episodes, shard_size)
    return [shard_size] * full + ([rest] if rest else [])


# ----------------------------------------------------------------------------- assembly


def _params(seed: int, episodes: int, shard_size: int, protocol: ProtocolConfig) -> dict[str, Any]:
    return {
        "seed": seed,
        "episodes": episodes,
        "shard_size": shard_size,
        "version": FORMAT_VERSION,
        "protocol": protocol.to_dict(),
    }


def _with_protocol(params: dict[str, Any]) -> dict[str, Any]:
    """Stores and manifests written before protocols existed are the ``ldmg`` protocol's."""
    return {"protocol": PROTOCOLS["ldmg"].to_dict(), **params}


def _assemble(
    out: Path, shard_dir: Path, sizes: list[int], params: dict[str, Any], extra: dict
) -> dict:
    parts = []
    for s in range(len(sizes)):
        part = load_shard(shard_path(shard_dir, s))
        if part is None:
            raise RuntimeError(f"shard {s} is missing or damaged; rerun to recollect it")
        parts.append(part)
    data = {k: np.concatenate([p[k] for p in parts]) for k in STEP_KEYS}
    lengths = np.concatenate([p["length"] for p in parts])
    labels = np.concatenate([p["label"] for p in parts])
    offsets = np.cumsum([0] + [int(p["layout"].max()) + 1 for p in parts[:-1]])
    layout_id = np.concatenate([p["layout"] + off for p, off in zip(parts, offsets, strict=True)])
    waypoint = np.concatenate([p["waypoint"] for p in parts])
    counters: dict[str, int] = {}
    for k in parts[0]:
        if parts[0][k].ndim == 0:
            counters[k] = int(sum(int(p[k]) for p in parts))
    episode_ends = np.cumsum(lengths).astype(np.int64)
    n_steps = int(episode_ends[-1])
    assert all(len(v) == n_steps for v in data.values())

    stats = {
        "steps": n_steps,
        "mean_episode_length": float(lengths.mean()),
        "label_counts": np.bincount(labels, minlength=4).tolist(),
        "waypoint_fraction": float(waypoint.mean()),
        "first_attempt_success_rate": counters["first_attempt_successes"]
        / max(1, counters["first_attempts"]),
        **counters,
    }
    write_store(
        out,
        data,
        episode_ends,
        labels,
        layout_id,
        extra_meta={"waypoint": waypoint},
        attrs={
            **params,
            "n_layouts": int(layout_id.max()) + 1,
            "stats": stats,
            **extra,
        },
    )
    return stats


def _store_matches(out: Path, params: dict[str, Any]) -> bool:
    import zarr

    try:
        attrs = dict(zarr.open_group(str(out), mode="r").attrs)
    except Exception:
        return False
    attrs = _with_protocol(attrs)
    return all(attrs.get(k) == v for k, v in params.items())


def collect(
    out: str | os.PathLike[str],
    episodes: int,
    seed: int = 0,
    workers: int = 2,
    shard_size: int = 500,
    progress: bool = True,
    keep_shards: bool = False,
    overwrite: bool = False,
    paths_png: str | os.PathLike[str] | None = "auto",
    protocol: str | ProtocolConfig = "ldmg",
    backend: str = "pymunk",
) -> dict[str, Any]:
    """Collect ``episodes`` demonstrations into the zarr store ``out`` (see the module doc)
    under ``protocol`` (a preset name or a :class:`ProtocolConfig`; recorded in the store's
    ``attrs["protocol"]``). ``backend`` "vector" simulates the shards of each worker
    together (:mod:`ldmg.benchmarks.cubetouch.data.collect_vector`; the same demos, under every protocol).
    Returns the store's stats plus ``seconds`` (this call's wall time)."""
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"--backend: expected one of {BACKENDS}, got {backend!r}")
    t0 = time.time()
    out = Path(out)
    sizes = shard_sizes(int(episodes), int(shard_size))
    proto = get_protocol(protocol)
    params = _params(int(seed), int(episodes), int(shard_size), proto)
    check_store_target(out, overwrite)  # not a file, not a directory this tool did not make
    if out.exists() and any(out.iterdir()):
        if not overwrite and _store_matches(out, params):
            print(f"{out} is already complete for these arguments; nothing to do")
            import zarr

            return {**dict(zarr.open_group(str(out), mode="r").attrs)["stats"], "seconds": 0.0}
        if not overwrite:
            raise FileExistsError(
                f"{out} exists and was made with other arguments; pass --overwrite"
            )
    shard_dir = out.with_name(out.name + ".shards")
    shard_dir.mkdir(parents=True, exist_ok=True)
    manifest = shard_dir / "manifest.json"
    if manifest.exists():
        old = _with_protocol(read_manifest(manifest))
        if old != params:
            raise ValueError(
                f"{shard_dir} holds shards of another run ({old}); delete it or rerun with "
                "the same --episodes/--seed/--shard-size/--protocol"
            )
    else:
        manifest.write_text(json.dumps(params) + "\n")

    todo = []
    done_eps = 0
    for s, n in enumerate(sizes):
        path = shard_path(shard_dir, s)
        if path.exists() and load_shard(path) is not None:
            done_eps += n
        else:
            todo.append((int(seed), s, n, str(shard_dir), proto.to_dict()))
    bar = tqdm(
        total=int(episodes), initial=done_eps, unit="ep", disable=not progress, smoothing=0.05
    )
    if done_eps:
        bar.write(f"resuming: {len(sizes) - len(todo)} of {len(sizes)} shards already collected")
    try:
        if backend == "vector":
            from ldmg.benchmarks.cubetouch.data.collect_vector import run_jobs

            for n in run_jobs(todo, int(workers)):
                bar.update(n)
        elif workers <= 1 or len(todo) <= 1:
            for job in todo:
                bar.update(work(job)[1])
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(processes=int(workers)) as pool:
                for _, n in pool.imap_unordered(work, todo):
                    bar.update(n)
    finally:
        bar.close()
    t_collect = time.time() - t0
    stats = _assemble(
        out, shard_dir, sizes, params, {"collect_seconds_last_run": round(t_collect, 1)}
    )
    if not keep_shards:
        remove_shards(shard_dir)
    if paths_png == "auto":
        name = out.name[: -len(".zarr")] if out.name.endswith(".zarr") else out.name
        paths_png = out.with_name(name + ".paths.png")
    if paths_png:
        from ldmg.benchmarks.cubetouch.data.store import CubeDataset
        from ldmg.benchmarks.cubetouch.figures.show import plot_demo_paths

        plot_demo_paths(CubeDataset(out), paths_png, seed=int(seed))
    stats["seconds"] = time.time() - t0
    return stats


# ----------------------------------------------------------------------------- command line


@dataclass(frozen=True)
class CollectCommand:
    """Collect scripted CubeTouch demonstrations into a zarr store (parallel, resumable,
    deterministic per seed). --config FILE.json supplies any option; flags given as well
    override it."""

    episodes: int = 100_000
    """demonstrations (multiple of 4)"""
    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("data/cubes.zarr")
    """the zarr store to write"""
    workers: int = 2
    """worker processes"""
    seed: int = 0
    protocol: Literal["dynaguide", "ldmg"] = "ldmg"
    """the expert, contact rule and demo schedule (docs/cubes.md, Protocols)"""
    shard_size: int = 500
    """episodes per shard (multiple of 4)"""
    keep_shards: bool = False
    """keep OUT.shards/ after assembling"""
    overwrite: bool = False
    """replace an existing store"""
    progress: bool = True
    """show a progress bar"""
    backend: Literal["pymunk", "vector"] = "pymunk"
    """simulator: a pymunk env per shard, or a worker's shards batched on the vector backend"""
    paths_png: str = "auto"
    """picture of some demonstrations ('auto': next to the store; '' for none)"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        bounds = {"episodes": MAX_EPISODES, "workers": 256, "shard_size": 100_000}
        for name, hi in bounds.items():
            v = getattr(self, name)
            lo = 4 if name != "workers" else 1
            if isinstance(v, int) and not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {v}")
            if isinstance(v, int) and name != "workers" and v % 4:
                raise ValueError(f"{name} must be a multiple of 4, got {v}")


PROG = "ldmg cubes collect"


def parse(argv: list[str], prog: str = PROG) -> CollectCommand:
    """``ldmg cubes collect``'s options from ``argv`` (and ``--config``)."""
    return parse_with_config(CollectCommand, argv, prog)


def run(args: CollectCommand) -> int:
    try:
        stats = collect(
            args.out,
            args.episodes,
            seed=args.seed,
            workers=args.workers,
            shard_size=args.shard_size,
            progress=args.progress,
            keep_shards=args.keep_shards,
            overwrite=args.overwrite,
            paths_png=args.paths_png or None,
            protocol=args.protocol,
            backend=args.backend,
        )
    except (ValueError, FileExistsError, RuntimeError) as exc:
        print(f"ldmg cubes collect: error: {exc}", file=sys.stderr)
        return 2
    counts = stats["label_counts"]
    total = sum(counts)
    share = ", ".join(f"{n} {100 * c / total:.2f}%" for n, c in zip("BRGY", counts, strict=True))
    print(
        f"{total} episodes, {stats['steps']} steps "
        f"(mean length {stats['mean_episode_length']:.1f}),"
        f" labels {share}; first-attempt expert success "
        f"{100 * stats['first_attempt_success_rate']:.2f}% of {stats['first_attempts']}; "
        f"{stats['layouts_dropped']} of {stats['layouts_drawn']} layouts dropped; "
        f"{stats['seconds']:.0f} s"
    )
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg cubes collect``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
