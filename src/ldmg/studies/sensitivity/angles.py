"""How wrong are the learned scorers' normals? The angle to the oracle's, along real rollouts.

    ldmg study angles [--layouts cube_blockade,diagonal]
        [--methods none,ldmg] [--guide oracle|classifier] [--models classifier,state,image]
        [--runs 50] [--seed 0] [--calls all|first] [--out results/angles] [--threads 1]

Each cell runs ``runs`` episodes of one method on one layout (the evaluation's batched
runner, the same start states and sampler noise as ``ldmg cubes eval``; guided methods use the
``--guide`` scorer, the oracle by default). At every denoiser call of every plan (``--calls
first``: the first of each level's M repeats only) the probe scores the chunk x_k that the
call saw with the oracle (``ldmg cubes eval --scorer oracle``'s defaults) and with each learned
scorer (``classifier``: the shipped classifier; ``state`` and ``image``: phi and the endpoint
h_theta of that encoder, ``ldmg cubes eval --scorer latent``'s defaults), on the same scene state,
and measures the angle between the two n_j = grad d_j / |grad d_j| of every obstacle j
(:func:`ldmg.perturb.normal_angles`; NaN where a gradient is zero, counted apart). The
rollouts themselves are not changed by the probe.

Per cell and per noise level k it keeps a histogram of the angles (0.25-degree bins, with
each bin's min and max) over every (call, episode, obstacle) and over the nearest obstacle
only (smallest oracle d_j), plus the cell's exact quantiles. OUT/angles.json pools the
histograms per layout and over everything: quantiles (10, 25, 50, 75, 90%) per k and each
model's overall medians (``median_all``, ``median_nearest``), which ``python -m
ldmg.studies.sensitivity.sweep --angles-json`` marks on the sensitivity figure. Pooled
quantiles are read off the histograms (off by less than a bin, exact where a bin holds a
single value). OUT/angles_all.png and OUT/angles_nearest.png draw them.
``--models ...,oracle`` adds the oracle against itself, whose angles are 0.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import torch
import tyro

from ldmg.benchmarks.cubetouch.evaluation.evaluate import OracleOptions
from ldmg.benchmarks.cubetouch.evaluation.rollout import METHODS, EvalSettings, make_scorer
from ldmg.benchmarks.cubetouch.figures.common import save_figure
from ldmg.benchmarks.cubetouch.scorers.oracle import OracleConfig, OracleScorerFactory
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES, normalise
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.benchmarks.cubetouch.sim.vector import make_batch_env
from ldmg.harness.cells import Cell, parse_shard, run_cells
from ldmg.harness.cli import parse_with_config, to_jsonable
from ldmg.harness.executors import ExecutorOptions
from ldmg.harness.results import CellResult, environment_info, write_results
from ldmg.harness.runner import BatchEnv, BatchStep, run_episodes
from ldmg.perturb import normal_angles
from ldmg.sampler import GuidedDDIMSampler, StepState
from ldmg.studies.sensitivity.cells import (
    build_factory,
    cell_line,
    executor_for,
    load_classifier_once,
    load_policy_once,
    parse_names,
    same_spec,
    scorer_spec,
)
from ldmg.studies.sensitivity.figures import plot_angles

PROG = "ldmg study angles"
MODELS = ("classifier", "state", "image", "oracle")
BIN_DEG = 0.25
N_BINS = 720  # 180 / BIN_DEG
QUANTILES = (10, 25, 50, 75, 90)


# ----------------------------------------------------------------------------- the probe


class TrackedEnv:
    """A :class:`BatchEnv` that remembers which of its rows are still running, in the
    runner's order (``np.flatnonzero(live)``), so that the probe can read their states."""

    def __init__(self, env: BatchEnv) -> None:
        self.env = env
        self.num_envs = env.num_envs
        self.outcome_names = env.outcome_names
        self.live = np.zeros(env.num_envs, dtype=bool)

    def reset(self, seeds: Sequence[int], options: Sequence[dict | None] | None = None) -> Any:
        obs = self.env.reset(seeds, options)
        self.live = np.ones(len(seeds), dtype=bool)
        return obs

    def step(self, actions: np.ndarray, rows: np.ndarray) -> BatchStep:
        res = self.env.step(actions, rows)
        self.live[np.asarray(rows)[res.terminated | res.truncated]] = False
        return res

    def live_rows(self) -> np.ndarray:
        return np.flatnonzero(self.live)

    def full_states(self, rows: np.ndarray) -> list[dict]:
        return self.env.full_states(rows)

    def trace(self, rows: np.ndarray) -> np.ndarray:
        return self.env.trace(rows)

    def close(self) -> None:
        self.env.close()


class _CallbackSampler:
    """The runner's sampler with the probe's callback added to every ``sample`` call."""

    def __init__(self, inner: GuidedDDIMSampler, callback: Any) -> None:
        self.inner = inner
        self.guidance = inner.guidance
        self.callback = callback

    def sample(self, *args: Any, **kwargs: Any) -> Any:
        if kwargs.get("callback") is not None:
            raise ValueError("the angle probe does not chain a second callback")
        kwargs["callback"] = self.callback
        return self.inner.sample(*args, **kwargs)


class AngleProbe:
    """Measures, at each denoiser call, the angle between each model's n_j and the oracle's.

    oracle: an :class:`OracleScorerFactory`; models: name -> ``factory(layout,
    full_states)``. ``record[name][k]`` collects (angles (B, J) float64, nearest (B,) int)
    per call; ``calls``: "all" or "first" (repeat 0 of each level).
    """

    def __init__(
        self, layout: Layout, oracle: Any, models: dict[str, Any], calls: str = "all"
    ) -> None:
        if calls not in ("all", "first"):
            raise ValueError(f"calls must be all or first, got {calls!r}")
        self.layout = layout
        self.oracle = oracle
        self.models = models
        self.calls = calls
        self.record: dict[str, dict[int, list[tuple[np.ndarray, np.ndarray]]]] = {
            m: {} for m in models
        }
        self.tracker: TrackedEnv | None = None

    def env_factory(self, make: Any) -> Any:
        """Wrap an ``env_factory(n)`` so that the probe sees the live rows' states."""

        def factory(n: int) -> TrackedEnv:
            self.tracker = TrackedEnv(make(n))
            return self.tracker

        return factory

    def callback_for(self, states: list[dict], cond: Any) -> Any:
        oracle = self.oracle(self.layout, states)
        models = {m: f(self.layout, states) for m, f in self.models.items()}

        def callback(state: StepState) -> None:
            if self.calls == "first" and state.repeat != 0:
                return None
            x = state.x.detach()
            k = torch.full((x.shape[0],), state.k, dtype=torch.long, device=x.device)
            ref = oracle(x, k, cond)
            nearest = torch.argmin(ref.dist, dim=1).cpu().numpy()
            for m, scorer in models.items():
                ang = normal_angles(scorer(x, k, cond), ref).cpu().numpy()
                self.record[m].setdefault(int(state.k), []).append((ang, nearest))
            return None

        return callback


class ProbedPolicy:
    """The policy, with the probe's callback in every sampler call (actions unchanged)."""

    def __init__(self, policy: Any, probe: AngleProbe) -> None:
        self.policy = policy
        self.probe = probe
        self.config = policy.config

    def predict_action(self, obs: torch.Tensor, sampler: Any = None, **kwargs: Any) -> Any:
        tracker = self.probe.tracker
        if tracker is None or sampler is None:
            raise ValueError("ProbedPolicy runs inside run_episodes with the probe's env")
        states = tracker.full_states(tracker.live_rows())
        agent = np.stack([normalise(np.asarray(s["agent_pos"])) for s in states])
        seen = obs[:, -1, :2].cpu().numpy()  # the state obs starts with the agent's xy
        if agent.shape != seen.shape or np.abs(agent - seen).max() > 1e-4:
            raise RuntimeError("the probe's live rows do not match the policy's batch")
        cond = self.policy.make_cond(obs)
        callback = self.probe.callback_for(states, cond)
        return self.policy.predict_action(obs, _CallbackSampler(sampler, callback), **kwargs)


# ----------------------------------------------------------------------------- summaries


def histogram(angles: np.ndarray) -> tuple[list[list[float]], int, int]:
    """(sparse histogram, finite n, NaNs) of angles in [0, 180] degrees: one entry
    [bin, count, min, max] per non-empty BIN_DEG bin (min and max of the values in it)."""
    a = np.asarray(angles, dtype=np.float64).ravel()
    fin = np.isfinite(a)
    v = a[fin]
    idx = np.clip((v / BIN_DEG).astype(np.int64), 0, N_BINS - 1)
    out = []
    for i in np.unique(idx):
        sel = v[idx == i]
        out.append([int(i), int(sel.size), round(float(sel.min()), 4), round(float(sel.max()), 4)])
    return out, int(fin.sum()), int((~fin).sum())


def hist_quantiles(
    sparse: Sequence[Sequence[float]], qs: Sequence[float] = QUANTILES
) -> list[float]:
    """Quantiles (percent) of a sparse histogram; [] when empty. Within a bin the values are
    taken as spread evenly from its min to its max, so a quantile is off by less than a bin
    (and exact where a bin holds one value, e.g. all zeros)."""
    rows = sorted((int(i), int(c), float(lo), float(hi)) for i, c, lo, hi in sparse)
    total = sum(c for _, c, _, _ in rows)
    if total == 0:
        return []
    out = []
    for q in qs:
        target = q / 100 * total
        seen = 0
        for _, c, lo, hi in rows:
            if seen + c >= target:
                f = (target - seen) / c
                out.append(round(lo + f * (hi - lo), 3))
                break
            seen += c
    return out


def merge_hists(hists: Sequence[Sequence[Sequence[float]]]) -> list[list[float]]:
    """The sum of sparse histograms (counts added, min and max kept), sparse."""
    acc: dict[int, list[float]] = {}
    for h in hists:
        for i, c, lo, hi in h:
            e = acc.setdefault(int(i), [0, lo, hi])
            e[0] += int(c)
            e[1], e[2] = min(e[1], lo), max(e[2], hi)
    return [[i, int(acc[i][0]), acc[i][1], acc[i][2]] for i in sorted(acc)]


def summarize_record(record: dict[int, list[tuple[np.ndarray, np.ndarray]]]) -> dict[str, Any]:
    """Per k: "all" and "nearest" histograms, counts and the exact quantiles."""
    out: dict[str, Any] = {}
    for k in sorted(record, reverse=True):
        ang = np.concatenate([a for a, _ in record[k]])  # (rows, J)
        near = np.concatenate([n for _, n in record[k]])
        sel = {"all": ang.ravel(), "nearest": ang[np.arange(len(near)), near]}
        out[str(k)] = {}
        for which, v in sel.items():
            hist, n, nan = histogram(v)
            fin = v[np.isfinite(v)]
            q = [round(float(x), 3) for x in np.percentile(fin, QUANTILES)] if fin.size else []
            out[str(k)][which] = {"hist": hist, "n": n, "nan": nan, "q": q}
    return out


def pool(cells: Sequence[dict], model: str) -> dict[str, Any]:
    """Cells' per-k histograms of ``model`` pooled: per k, "all"/"nearest" q, n, nan."""
    per_k: dict[str, dict[str, list]] = {}
    for c in cells:
        for k, d in c["angles"].get(model, {}).items():
            for which in ("all", "nearest"):
                per_k.setdefault(k, {}).setdefault(which, []).append(d[which])
    out = {}
    for k in sorted(per_k, key=int, reverse=True):
        out[k] = {}
        for which, parts in per_k[k].items():
            hist = merge_hists([p["hist"] for p in parts])
            out[k][which] = {
                "q": hist_quantiles(hist),
                "n": sum(p["n"] for p in parts),
                "nan": sum(p["nan"] for p in parts),
            }
    return out


def summarize(cells: Sequence[dict], models: Sequence[str]) -> dict[str, Any]:
    """angles.json's "models": per model, per layout and pooled per-k quantiles, and the
    overall medians over every k (``median_all``, ``median_nearest``)."""
    out: dict[str, Any] = {}
    layouts = list(dict.fromkeys(c["layout"] for c in cells))
    for m in models:
        entry: dict[str, Any] = {
            "per_layout": {
                lay: pool([c for c in cells if c["layout"] == lay], m) for lay in layouts
            },
            "pooled": pool(cells, m),
        }
        for which in ("all", "nearest"):
            parts = [d[which]["hist"] for c in cells for d in c["angles"].get(m, {}).values()]
            q = hist_quantiles(merge_hists(parts), (50,))
            entry[f"median_{which}"] = q[0] if q else None
        out[m] = entry
    return out


# ----------------------------------------------------------------------------- one cell


def measure_cell(
    policy: Any,
    classifier: Any,
    layout: str | Layout,
    method: str,
    runs: int,
    seed: int,
    settings: EvalSettings,
    models: Sequence[str],
    guide: str = "oracle",
    oracle: OracleConfig | None = None,
    calls: str = "all",
) -> tuple[CellResult, dict[str, Any]]:
    """Run one cell with the probe; returns the cell's result and, per model, the per-k
    summary (:func:`summarize_record`)."""
    layout = get_layout(layout)
    guidance = settings.guidance(method)
    n_exec = settings.n_action_steps or policy.config.n_action_steps
    a0 = getattr(policy.config, "action_start", 0)
    oracle_factory = OracleScorerFactory(policy, oracle or OracleConfig())
    factories = {m: build_factory(scorer_spec(m), policy, classifier) for m in models}
    probe = AngleProbe(layout, oracle_factory, factories, calls)

    def make(n: int) -> BatchEnv:
        return make_batch_env(
            settings.backend,
            layout,
            n,
            settings.horizon,
            contact=settings.contact,
            layout_redraw=settings.layout_redraw,
            layout_shuffle=settings.layout_shuffle,
        )

    scorer = scorer_factory = None
    if guidance.guided:
        if guide == "classifier":
            scorer = make_scorer(classifier, layout)
        elif guide == "oracle":
            scorer_factory = lambda env, rows: oracle_factory(layout, env.full_states(rows))  # noqa: E731
        else:
            raise ValueError(f"guide must be oracle or classifier, got {guide!r}")
    ep = run_episodes(
        probe.env_factory(make),
        ProbedPolicy(policy, probe),
        GuidedDDIMSampler(policy.config.schedule, guidance),
        runs,
        seed,
        n_exec=n_exec,
        action_start=a0,
        obs_horizon=policy.config.obs_horizon,
        scorer=scorer,
        scorer_factory=scorer_factory,
        batch=settings.batch,
        progress=False,
    )
    res = CellResult.from_episodes(
        ep,
        layout=layout.name,
        method=method,
        seed=seed,
        outcome_names=CUBE_NAMES,
        target=layout.target,
        avoid=layout.avoid,
        keep=False,
        extra={"plans": ep.plans},
    )
    return res, {m: summarize_record(probe.record[m]) for m in models}


def run_angle_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """One cell from its spec: layout, method, runs, seed, settings, models, guide, oracle
    (OracleConfig fields), calls, policy (checkpoint or None)."""
    policy = load_policy_once(spec.get("policy"))
    classifier = load_classifier_once(None)
    cpu0 = time.process_time()
    res, angles = measure_cell(
        policy,
        classifier,
        spec["layout"],
        spec["method"],
        spec["runs"],
        spec["seed"],
        EvalSettings(**spec.get("settings", {})),
        spec["models"],
        spec.get("guide", "oracle"),
        OracleConfig(**spec.get("oracle", {})),
        spec.get("calls", "all"),
    )
    cpu = round(time.process_time() - cpu0, 3)
    return {**res.to_dict(), "angles": angles, "cpu_s": cpu, "spec": spec}


# ----------------------------------------------------------------------------- command


@dataclass(frozen=True)
class AnglesCommand:
    """The angle between each learned scorer's obstacle normals and the oracle's, at every
    denoiser call along real rollouts, per noise level k. Writes OUT/cells/,
    OUT/angles.json and two figures. --config FILE.json supplies any option."""

    OUTPUTS: ClassVar[dict[str, str]] = {"out": "dir"}  # checked before any work
    out: Path = Path("results/angles")
    """output directory"""
    layouts: str = "cube_blockade,diagonal"
    """comma-separated built-in layouts or layout JSON files"""
    methods: str = "none,ldmg"
    """comma-separated methods whose rollouts are probed"""
    guide: Literal["oracle", "classifier"] = "oracle"
    """the scorer that guides the guided methods' rollouts"""
    models: str = "classifier,state,image"
    """learned scorers to compare with the oracle (oracle: itself, a check)"""
    runs: int = 50
    """episodes per cell"""
    seed: int = 0
    calls: Literal["all", "first"] = "all"
    """probe every denoiser call, or only the first of each level's M repeats"""
    settings: EvalSettings = field(default_factory=EvalSettings)
    oracle: OracleOptions = field(default_factory=OracleOptions)
    oracle_variant: Literal["path", "endpoint"] = "path"
    """the oracle's distances from the simulated path or from its endpoint"""
    policy: Path | None = None
    """policy checkpoint directory (default: the bundled one)"""
    threads: int = 0
    """torch threads (0: torch's default; per Ray task: at least 1)"""
    shard: Annotated[str, tyro.conf.arg(metavar="I/N")] = "0/1"
    """run every N-th cell from the I-th"""
    assemble_only: bool = False
    """run nothing; assemble the finished cells"""
    progress: bool = True
    """print a line per finished cell"""
    execution: ExecutorOptions = field(default_factory=ExecutorOptions)
    """where the cells run (--executor local|ray, --workers N, --address HOST:PORT)"""
    config: Path | None = None
    """a JSON file of these options (flags given as well override it)"""

    def __post_init__(self) -> None:
        if not isinstance(self.methods, str):
            return  # tyro's placeholder while it builds the parser
        parse_names(self.methods, "methods", METHODS)
        parse_names(self.models, "models", MODELS)
        if not [s for s in self.layouts.split(",") if s.strip()]:
            raise ValueError("layouts must name at least one layout")
        if isinstance(self.runs, int) and self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if isinstance(self.threads, int) and self.threads < 0:
            raise ValueError(f"threads must be >= 0, got {self.threads}")
        if isinstance(self.shard, str):
            parse_shard(self.shard)


def parse(argv: list[str], prog: str = PROG) -> AnglesCommand:
    """The command's options from ``argv`` (and ``--config``)."""
    return parse_with_config(AnglesCommand, argv, prog)


def angle_cells(cmd: AnglesCommand) -> list[Cell]:
    """Every (layout, method) cell of the measurement."""
    oracle = cmd.oracle.config(cmd.oracle_variant, cmd.settings.n_action_steps)
    cells = []
    for lay in [s.strip() for s in cmd.layouts.split(",") if s.strip()]:
        name = get_layout(lay).name
        for m in parse_names(cmd.methods, "methods", METHODS):
            spec = {
                "layout": lay,
                "method": m,
                "runs": cmd.runs,
                "seed": cmd.seed,
                "settings": cmd.settings.to_dict(),
                "models": list(parse_names(cmd.models, "models", MODELS)),
                "guide": cmd.guide,
                "oracle": oracle.to_dict(),
                "calls": cmd.calls,
                "policy": None if cmd.policy is None else str(cmd.policy.resolve()),
            }
            cells.append(Cell(f"{name}__{m}__{cmd.guide}", spec))
    return cells


def run(cmd: AnglesCommand) -> int:
    cells = angle_cells(cmd)
    models = parse_names(cmd.models, "models", MODELS)
    t0 = time.time()

    def show(cell: Cell, d: dict) -> None:
        if cmd.progress:
            print(cell_line(d), flush=True)

    with executor_for(cmd.execution, cmd.threads) as ex:
        done, complete = run_cells(
            cells,
            run_angle_cell,
            cmd.out,
            shard=parse_shard(cmd.shard),
            same=same_spec,
            executor=ex,
            assemble_only=cmd.assemble_only,
            on_done=show,
        )
    summary = summarize(done, models) if done else {}
    config = {
        "command": PROG,
        "cli": to_jsonable(cmd, skip=("config",)),
        "bin_deg": BIN_DEG,
        "quantiles": list(QUANTILES),
        "cells_total": len(cells),
        "cells_done": len(done),
        "environment": environment_info(),
        "seconds_this_call": round(time.time() - t0, 1),
    }
    light = [{k: v for k, v in c.items() if k != "angles"} for c in done]
    for c, d in zip(light, done, strict=True):
        c["angles_q"] = {
            m: {k: {w: e[w]["q"] for w in ("all", "nearest")} for k, e in per_k.items()}
            for m, per_k in d["angles"].items()
        }
    cmd.out.mkdir(parents=True, exist_ok=True)
    write_results(cmd.out / "results.json", config, light)
    text = json.dumps({"config": config, "models": summary}, indent=2) + "\n"
    (cmd.out / "angles.json").write_text(text)
    if summary:
        for which in ("all", "nearest"):
            save_figure(plot_angles(summary, which), cmd.out / f"angles_{which}.png")
        for m, e in summary.items():
            print(
                f"{m:>10s}: median angle to the oracle's n_j {e['median_all']} deg (all), "
                f"{e['median_nearest']} deg (nearest obstacle)",
                flush=True,
            )
    state = "all" if complete else "not all"
    print(f"{len(done)} of {len(cells)} cells finished ({state}); wrote {cmd.out}", flush=True)
    return 0


def main(argv: list[str] | None = None, prog: str = PROG) -> int:
    """``ldmg study angles``: parse ``argv`` (``sys.argv[1:]`` when None) and run it; a user error
    is one line on stderr and exit status 2."""
    from ldmg.harness.cli import command_main

    return command_main(argv, prog, parse, run)
