"""``ldmg collect``: scripted CubeTouch demonstrations into a zarr store.

The run is cut into shards of ``--shard-size`` episodes (default 500 = 125 layouts). Shard
``s`` draws everything from ``numpy.random.SeedSequence([seed, s])``, so the data depend on
the seed, the shard size and the protocol only, never on the number of workers. Under the
``ldmg`` protocol (the default) each layout drawn from the ``random`` distribution is
demonstrated toward all four cubes (one kept demo per cube, labels 0..3, up to 10 tries per
cube); a layout where some cube fails 10 times is dropped with all its demos and a new one
drawn. ``--protocol dynaguide`` uses DynaGuide's expert, contact rule and schedule (see
:mod:`ldmg.cubes.protocol`); the protocol is recorded in the store's ``attrs["protocol"]``.
Workers write each finished shard atomically (a temporary file, then a rename) into
``OUT.shards/``; a rerun skips the shards that exist, so a killed run continues where it
stopped and never keeps half an episode. Once every shard exists they are assembled into the
zarr store at ``--out`` (written beside it, then renamed) and a picture of some
demonstrations is written next to it (``OUT`` minus ``.zarr`` plus ``.paths.png``).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Generator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ldmg.cubes.data import FORMAT_VERSION, STEP_KEYS, write_store
from ldmg.cubes.expert import MAX_DEMO_STEPS, BezierExpert, Demo, run_demo
from ldmg.cubes.layouts import LAYOUTS
from ldmg.cubes.protocol import PROTOCOLS, ProtocolConfig, get_protocol
from ldmg.harness.cli import parse_with_config

__all__ = [
    "FORMAT_VERSION",
    "CollectCommand",
    "collect",
    "collect_shard",
    "main",
    "parse",
    "shard_sizes",
]

MAX_FAILURES = 10  # tries per cube before its layout is dropped
BACKENDS = ("pymunk", "vector")
OUTCOMES = ("ok", "wrong_cube", "too_early", "out_of_bounds", "timeout")
COUNTERS = (
    *(f"outcome_{k}" for k in OUTCOMES),
    "layouts_drawn",
    "layouts_dropped",
    "first_attempts",
    "first_attempt_successes",
    "unchecked_plans",
)


def shard_sizes(episodes: int, shard_size: int) -> list[int]:
    """Episodes per shard: full shards of ``shard_size`` and one smaller last shard."""
    if episodes <= 0 or episodes % 4:
        raise ValueError(f"--episodes: must be a positive multiple of 4, got {episodes}")
    if shard_size <= 0 or shard_size % 4:
        raise ValueError(f"--shard-size: must be a positive multiple of 4, got {shard_size}")
    full, rest = divmod(episodes, shard_size)
    return [shard_size] * full + ([rest] if rest else [])


# A demo schedule is a generator: it yields (start state, target cube) for each attempt, is
# sent the attempt's Demo, and returns (the kept demos, their layout ids within the shard).
# collect_shard drives it with the pymunk env; collect_vector drives it with batched lanes.
Schedule = Generator[tuple[dict, int], Demo, tuple[list[Demo], np.ndarray]]


def collect_shard(
    seed: int, shard_index: int, n_episodes: int, protocol: str | ProtocolConfig = "ldmg"
) -> dict[str, Any]:
    """Collect one shard (``n_episodes`` a multiple of 4) under ``protocol``'s expert, contact
    rule and demo schedule. Returns per-step arrays (the keys of :data:`STEP_KEYS`),
    per-episode ``length``, ``label``, ``layout`` (index of the kept layout inside the
    shard), ``waypoint`` (the plan bent through a waypoint), and counters."""
    from ldmg.cubes.env import CubeTouchEnv

    proto = get_protocol(protocol)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(shard_index)]))
    env = CubeTouchEnv(obs_mode="state", max_episode_steps=MAX_DEMO_STEPS, **proto.env_kwargs())
    expert = BezierExpert(**proto.expert_options())
    tally: Counter[str] = Counter()
    schedule = demo_schedule(proto, rng, n_episodes, tally)
    try:
        request = next(schedule)
        while True:
            state, target = request
            request = schedule.send(run_demo(env, target, rng, expert, start_state=state))
    except StopIteration as stop:
        flat, layout_of = stop.value
    env.close()
    return shard_arrays(flat, layout_of, tally)


def shard_arrays(flat: list[Demo], layout_of: np.ndarray, tally: Counter) -> dict[str, Any]:
    """A shard file's arrays: the kept demos' steps, per-episode fields and the counters."""
    out: dict[str, Any] = {k: np.concatenate([getattr(d, k) for d in flat]) for k in STEP_KEYS}
    out["length"] = np.array([d.length for d in flat], np.int64)
    out["label"] = np.array([d.target for d in flat], np.int64)
    out["layout"] = np.asarray(layout_of, np.int64)
    out["waypoint"] = np.array([d.plan.waypoint is not None for d in flat], bool)
    for k in COUNTERS:
        out[k] = np.array(tally[k], np.int64)
    return out


def demo_schedule(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """The protocol's demo schedule (see :data:`Schedule`), counting into ``tally``."""
    if proto.demo_schedule == "sequential":
        return _sequential(proto, rng, n_episodes, tally)
    return _per_layout(proto, rng, n_episodes, tally)


def _draw_start(proto: ProtocolConfig, rng: np.random.Generator, tally: Counter) -> dict:
    """A start state of the ``random`` layout, counted in ``tally``."""
    agent, cubes, angles = LAYOUTS["random"].sample(rng, **proto.layout_sample_kwargs())
    tally["layouts_drawn"] += 1
    return {"agent_pos": agent, "agent_vel": np.zeros(2), "cube_pos": cubes, "cube_angle": angles}


def _attempt(
    state: dict, target: int, tally: Counter, first: bool
) -> Generator[tuple[dict, int], Demo, Demo]:
    """One attempt from ``state`` toward ``target``: yields the request, is sent the Demo,
    counts it in ``tally`` and returns it."""
    demo = yield state, target
    tally[f"outcome_{demo.outcome}"] += 1
    tally["unchecked_plans"] += not demo.plan.checked
    if first:
        tally["first_attempts"] += 1
        tally["first_attempt_successes"] += demo.success
    return demo


def _per_layout(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """This project's schedule: each layout is demonstrated toward all four cubes (labels
    0..3), up to 10 tries per cube; a layout where a cube fails 10 times is dropped whole."""
    kept: list[list[Demo]] = []
    while len(kept) < n_episodes // 4:
        state = _draw_start(proto, rng, tally)
        demos = []
        for target in range(4):
            for attempt in range(MAX_FAILURES):
                demo = yield from _attempt(state, target, tally, attempt == 0)
                if demo.success:
                    demos.append(demo)
                    break
            else:
                break
        if len(demos) < 4:
            tally["layouts_dropped"] += 1
            continue
        kept.append(demos)
    return [d for demos in kept for d in demos], np.repeat(np.arange(len(kept)), 4)


def _sequential(
    proto: ProtocolConfig, rng: np.random.Generator, n_episodes: int, tally: Counter
) -> Schedule:
    """DynaGuide's schedule: kept demo i targets cube i mod 4; a new layout is drawn before
    every demo with i mod 4 == 0 and after 10 failed tries in a row (counted as dropped; the
    demos already kept on it stay). Layout ids count the layouts that kept a demo."""
    flat: list[Demo] = []
    layout_of: list[int] = []
    n_ids, current = 0, -1
    state: dict = {}
    for i in range(n_episodes):
        if i % 4 == 0:
            state, current = _draw_start(proto, rng, tally), -1
        failures = 0
        while True:
            demo = yield from _attempt(state, i % 4, tally, failures == 0)
            if demo.success:
                break
            failures += 1
            if failures == MAX_FAILURES:
                tally["layouts_dropped"] += 1
                state, current, failures = _draw_start(proto, rng, tally), -1, 0
        if current < 0:
            current, n_ids = n_ids, n_ids + 1
        flat.append(demo)
        layout_of.append(current)
    return flat, np.asarray(layout_of)


# ----------------------------------------------------------------------------- shards on disk


def _shard_path(shard_dir: Path, s: int) -> Path:
    return shard_dir / f"shard_{s:05d}.npz"


def _write_atomic(path: Path, arrays: dict[str, Any]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(buf.getbuffer())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _load_shard(path: Path) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception:  # a damaged file is recollected
        return None


def _work(job: tuple[int, int, int, str, dict]) -> tuple[int, int]:
    seed, s, n, shard_dir, protocol = job
    arrays = collect_shard(seed, s, n, protocol)
    _write_atomic(_shard_path(Path(shard_dir), s), arrays)
    return s, n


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
        part = _load_shard(_shard_path(shard_dir, s))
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
    together (:mod:`ldmg.cubes.collect_vector`; the same demos, under every protocol).
    Returns the store's stats plus ``seconds`` (this call's wall time)."""
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"--backend: expected one of {BACKENDS}, got {backend!r}")
    t0 = time.time()
    out = Path(out)
    sizes = shard_sizes(int(episodes), int(shard_size))
    proto = get_protocol(protocol)
    params = _params(int(seed), int(episodes), int(shard_size), proto)
    if out.exists():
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
        old = _with_protocol(json.loads(manifest.read_text()))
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
        path = _shard_path(shard_dir, s)
        if path.exists() and _load_shard(path) is not None:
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
            from ldmg.cubes.collect_vector import run_jobs

            for n in run_jobs(todo, int(workers)):
                bar.update(n)
        elif workers <= 1 or len(todo) <= 1:
            for job in todo:
                bar.update(_work(job)[1])
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(processes=int(workers)) as pool:
                for _, n in pool.imap_unordered(_work, todo):
                    bar.update(n)
    finally:
        bar.close()
    t_collect = time.time() - t0
    stats = _assemble(
        out, shard_dir, sizes, params, {"collect_seconds_last_run": round(t_collect, 1)}
    )
    if not keep_shards:
        shutil.rmtree(shard_dir)
    if paths_png == "auto":
        name = out.name[: -len(".zarr")] if out.name.endswith(".zarr") else out.name
        paths_png = out.with_name(name + ".paths.png")
    if paths_png:
        from ldmg.cubes.data import CubeDataset
        from ldmg.cubes.show import plot_demo_paths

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


def parse(argv: list[str], prog: str = "ldmg collect") -> CollectCommand:
    """``ldmg collect``'s options from ``argv`` (and ``--config``)."""
    return parse_with_config(CollectCommand, argv, prog)


def main(args: CollectCommand) -> int:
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
        print(f"ldmg collect: error: {exc}", file=sys.stderr)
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


if __name__ == "__main__":  # pragma: no cover
    from ldmg.harness.cli import run_command

    prog = "python -m ldmg.cubes.collect"
    raise SystemExit(run_command(prog, lambda: main(parse(sys.argv[1:], prog))))
