"""What the geometry studies share: scorers built from a JSON spec, and the cell runner.

A study cell is one :func:`~ldmg.benchmarks.cubetouch.evaluation.rollout.run_cell` call described by
a
JSON-able spec (what a Ray worker receives)::

    {"layout": "diagonal", "method": "ldmg", "runs": 200, "seed": 0,
     "settings": {...EvalSettings fields...},
     "scorer": {"kind": "oracle", "oracle": {...OracleConfig fields...}},
     "perturb": {"angle_deg": 20.0, "dist_log_sigma": 0.0, "seed": 123},   # optional
     "policy": null, "classifier": null,                                    # checkpoints
     "diagnostics": true}                                                   # optional

Scorer kinds: ``classifier`` (the shipped noisy-chunk classifier, Table I's scorer),
``state`` and ``image`` (phi and the endpoint h_theta of that encoder, the latent scorer of
``ldmg cubes eval --scorer latent`` with its defaults: sigma 0.1, squared metric, 20 condition
frames per outcome built with seed 0) and ``oracle``
(:mod:`ldmg.benchmarks.cubetouch.scorers.oracle`). With
``perturb`` the scorer is wrapped in :class:`ldmg.perturb.PerturbedScorer`, one generator per
cell seeded from ``perturb["seed"]`` and drawn from in the order of the scorer's calls, so a
cell is reproducible; ``angle_deg = 0`` and ``dist_log_sigma = 0`` return the base scorer's
scores exactly. With ``diagnostics`` the cell also records the geometry summary of
:func:`ldmg.benchmarks.cubetouch.evaluation.diagnostics.summarize_diagnostics` (not for ``none``,
which calls
no scorer). Models are loaded once per process.
"""

from __future__ import annotations

import contextlib
import functools
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ldmg.benchmarks.cubetouch.evaluation.diagnostics import summarize_diagnostics
from ldmg.benchmarks.cubetouch.evaluation.rollout import (
    METHODS,
    EvalSettings,
    make_scorer,
    run_cell,
)
from ldmg.benchmarks.cubetouch.scorers.latent.io import load_latent_models
from ldmg.benchmarks.cubetouch.scorers.latent.scorer import LatentScorerFactory
from ldmg.benchmarks.cubetouch.scorers.oracle import OracleConfig, OracleScorerFactory
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.harness.executors import Executor, ExecutorOptions
from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
)
from ldmg.perturb import PerturbedScorer
from ldmg.scorers import Scorer

SCORER_KINDS = ("classifier", "state", "image", "oracle")
LATENT_SIGMA = 0.1  # ldmg cubes eval's latent default (docs/latent.md)
NO_GEOMETRY = ("none", "positive")  # methods that never read d_j or grad d_j
ORACLE_METHODS = tuple(m for m in METHODS if m != "dng")  # dng needs a posterior


def scorer_spec(kind: str, oracle: OracleConfig | None = None) -> dict[str, Any]:
    """The ``"scorer"`` entry of a cell spec for ``kind`` (see the module docstring)."""
    if kind not in SCORER_KINDS:
        raise ValueError(f"scorer kind must be one of {SCORER_KINDS}, got {kind!r}")
    if kind == "oracle":
        return {"kind": kind, "oracle": (oracle or OracleConfig()).to_dict()}
    if kind in ("state", "image"):
        return {"kind": kind, "variant": "endpoint", "sigma": LATENT_SIGMA, "metric": "squared"}
    return {"kind": kind}


def perturb_seed(seed: int, angle_deg: float, dist_log_sigma: float) -> int:
    """The PerturbedScorer generator's seed of a cell: the same for every rule and layout at
    one (seed, angle, sigma), so the rules of one setting draw the same random stream."""
    tag = zlib.crc32(f"{float(angle_deg):.6g}/{float(dist_log_sigma):.6g}".encode())
    return int(np.random.SeedSequence([int(seed), tag]).generate_state(1)[0])


@functools.cache
def _policy(path: str) -> Any:
    return load_policy(Path(path))


@functools.cache
def _classifier(path: str) -> Any:
    return load_classifier(Path(path))


@functools.cache
def _latent_factory(phi: str, variant: str, sigma: float, metric: str) -> LatentScorerFactory:
    encoder, dynamics = load_latent_models(None, None, phi, variant)
    return LatentScorerFactory(encoder, dynamics, sigma=sigma, metric=metric)  # type: ignore[arg-type]


def load_policy_once(path: str | Path | None = None) -> Any:
    """The policy at ``path`` (None: the shipped one), loaded once per process."""
    return _policy(str(Path(path or default_policy_path()).resolve()))


def load_classifier_once(path: str | Path | None = None) -> Any:
    """The classifier at ``path`` (None: the shipped one), loaded once per process."""
    return _classifier(str(Path(path or default_classifier_path()).resolve()))


class ClassifierFactory:
    """``factory(layout, full_states) -> ClassifierScorer`` (the states are not needed: the
    classifier reads the observation from the sampler's ``cond``)."""

    def __init__(self, classifier: torch.nn.Module) -> None:
        self.classifier = classifier

    def __call__(self, layout: str | Layout, full_states: list[dict]) -> Scorer:
        return make_scorer(self.classifier, get_layout(layout))

    @property
    def info(self) -> dict[str, Any]:
        return {"kind": "classifier"}


class PerturbedFactory:
    """``factory(layout, full_states)``: the base factory's scorer wrapped in a
    :class:`~ldmg.perturb.PerturbedScorer` that draws from one generator seeded once."""

    def __init__(self, base: Any, angle_deg: float, dist_log_sigma: float, seed: int) -> None:
        self.base = base
        self.angle_deg = float(angle_deg)
        self.dist_log_sigma = float(dist_log_sigma)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def __call__(self, layout: str | Layout, full_states: list[dict]) -> Scorer:
        base = self.base(layout, full_states)
        return PerturbedScorer(base, self.angle_deg, self.dist_log_sigma, self.generator)

    @property
    def info(self) -> dict[str, Any]:
        return {
            **getattr(self.base, "info", {}),
            "perturb": {
                "angle_deg": self.angle_deg,
                "dist_log_sigma": self.dist_log_sigma,
                "seed": self.seed,
            },
        }


def build_factory(scorer: dict[str, Any], policy: Any, classifier: Any) -> Any:
    """A ``scorer_factory`` for :func:`run_cell` from a spec's ``"scorer"`` entry."""
    kind = scorer.get("kind")
    if kind == "oracle":
        return OracleScorerFactory(policy, OracleConfig(**scorer.get("oracle", {})))
    if kind in ("state", "image"):
        return _latent_factory(
            kind,
            scorer.get("variant", "endpoint"),
            float(scorer.get("sigma", LATENT_SIGMA)),
            scorer.get("metric", "squared"),
        )
    if kind == "classifier":
        return ClassifierFactory(classifier)
    raise ValueError(f"scorer kind must be one of {SCORER_KINDS}, got {kind!r}")


def run_study_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one cell from its spec (module docstring); returns ``CellResult.to_dict()`` plus
    ``"scale"``, ``"scorer"`` (what the scorer was, with the perturbation), ``"cpu_s"`` (this
    process's CPU seconds for the cell, model loading excluded: on a shared machine a better
    measure of its cost than ``wall_s``), ``"spec"`` and ``"checkpoints"`` (the sha256 of the
    policy's and the classifier's weights).

    A classifier cell without perturbation runs through ``run_cell``'s own classifier scorer
    (which gives the posterior that ``dng`` reads); PerturbedScorer keeps no posterior."""
    policy = load_policy_once(spec.get("policy"))
    classifier = load_classifier_once(spec.get("classifier"))
    cpu0 = time.process_time()
    settings = EvalSettings(**spec.get("settings", {}))
    scorer = spec.get("scorer", {"kind": "classifier"})
    perturb = spec.get("perturb")
    factory = None
    if scorer.get("kind") != "classifier" or perturb:
        factory = build_factory(scorer, policy, classifier)
    if perturb:
        factory = PerturbedFactory(
            factory, perturb["angle_deg"], perturb["dist_log_sigma"], perturb["seed"]
        )
    res = run_cell(
        policy,
        classifier,
        spec["layout"],
        spec["method"],
        spec["runs"],
        spec["seed"],
        settings,
        progress=False,
        collect_diagnostics=bool(spec.get("diagnostics")) and spec["method"] != "none",
        scorer_factory=factory,
    )
    info = factory.info if factory is not None else {"kind": "classifier"}
    cpu = round(time.process_time() - cpu0, 3)
    # The spec names a checkpoint by path (None: the shipped one), which changes over time;
    # the hashes say which weights made the cell.
    checkpoints = {
        "policy": getattr(policy, "checkpoint", {}).get("sha256"),
        "classifier": getattr(classifier, "checkpoint", {}).get("sha256"),
    }
    out = {
        **res.to_dict(),
        "scale": settings.scale,
        "scorer": info,
        "cpu_s": cpu,
        "spec": spec,
        "checkpoints": checkpoints,
    }
    if spec.get("diagnostics"):
        out["diagnostics"] = summarize_diagnostics(res.diagnostics)
    return out


def same_spec(done: dict, cell: Any) -> bool:
    """``run_cells``' ``same``: a finished file is this cell when it holds the same spec."""
    return done.get("spec") == cell.spec


def arrival(cell: dict) -> tuple[float, float, float]:
    """(rate, lo, hi) of reaching the cell's target, over all its runs (Wilson 95%)."""
    t = cell["target"]
    lo, hi = cell["ci95"][t]
    return float(cell["rates"][t]), float(lo), float(hi)


def cell_line(cell: dict) -> str:
    """One progress line for a finished cell."""
    rates = ", ".join(f"{k} {100 * v:.0f}%" for k, v in cell["rates"].items())
    return f"{cell['layout']:>16s} {cell['method']:>12s}: {rates}  ({cell['wall_s']:.1f} s)"


def number_slug(x: float) -> str:
    """A number for a cell key: 0.25 -> "0p25", 10 -> "10"."""
    return f"{float(x):g}".replace(".", "p").replace("-", "m")


def parse_numbers(text: str, field: str, lo: float, hi: float) -> tuple[float, ...]:
    """A comma-separated list of numbers in [lo, hi], distinct; ValueError naming ``field``."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"{field} must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise ValueError(f"{field} must list at least one number, got {text!r}")
    bad = [v for v in values if not lo <= v <= hi]
    if bad:
        raise ValueError(f"{field} must lie in [{lo:g}, {hi:g}], got {bad}")
    if len(set(values)) != len(values):
        raise ValueError(f"{field} lists a value twice: {text!r}")
    return values


def parse_names(text: str, field: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """A comma-separated list of names from ``allowed``; ValueError naming ``field``."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in allowed]
    if bad or not names:
        raise ValueError(f"{field}: unknown {bad or text!r}; choose from {', '.join(allowed)}")
    if len(set(names)) != len(names):
        raise ValueError(f"{field} lists a name twice: {text!r}")
    return names


def parse_oracle_methods(text: str, field: str = "methods") -> tuple[str, ...]:
    """``parse_names`` over the methods an oracle-scored cell can run: all but ``dng``,
    which reads a posterior the oracle has not (refused with that reason)."""
    if "dng" in [m.strip() for m in text.split(",")]:
        raise ValueError(f"{field}: dng reads the scorer's posterior, which the oracle has not")
    return parse_names(text, field, ORACLE_METHODS)


@contextlib.contextmanager
def executor_for(execution: ExecutorOptions, threads: int) -> Iterator[Executor]:
    """The executor ``execution`` names: local (torch threads set here when ``threads`` > 0)
    or Ray (``threads`` torch threads per task, at least 1), closed afterwards."""
    if execution.executor == "local" and threads:
        torch.set_num_threads(threads)
    with execution.open(max(1, threads)) as ex:
        yield ex
