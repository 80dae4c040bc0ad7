"""Counts pinned for the shipped policy and classifier: the same seed must keep giving the
same episodes, on both CubeTouch backends.

The first pins were measured with the code of commit 328d3fe, before the harness redesign,
and held through it. When the shipped policy was replaced by ``size_s28k_seed1``
(2026-12-21, TRAINING.md) the pins were measured again with that policy, on an AVX2 EPYC
with torch's AVX2 kernels and again forced to DEFAULT (``ATEN_CPU_CAPABILITY=default``):
the same episodes both ways. A 200-run cell can differ by a few runs between kernel paths
(README, "Same seed, same counts, on the same kernels")."""

from __future__ import annotations

import pytest

from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
)

# 6 runs, seed 7, the shipped policy of 2026-12-21 (sha256 b39cc2a6...).
PINNED = {
    ("cube_blockade", "ldmg", EvalSettings(horizon=60)): (
        [1, 1, 1, 1, 0, 1],
        [24, 37, 21, 25, 59, 8],
    ),
    ("diagonal", "additive", EvalSettings(horizon=60, batch=3)): (
        [-1, 1, 1, -1, -1, -1],
        [60, 51, 51, 60, 60, 60],
    ),
    ("cube_blockade", "none", EvalSettings(horizon=40, repeat="renoise")): (
        [1, -1, 1, -1, -1, 1],
        [32, 40, 21, 40, 40, 8],
    ),
}


@pytest.fixture(scope="module")
def models():
    return load_policy(default_policy_path()), load_classifier(default_classifier_path())


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["pymunk", "vector"])
@pytest.mark.parametrize("cell", list(PINNED), ids=lambda c: f"{c[0]}-{c[1]}")
def test_counts_match_the_pinned_ones(models, cell, backend):
    import dataclasses

    layout, method, settings = cell
    settings = dataclasses.replace(settings, backend=backend)
    res = run_cell(*models, layout, method, 6, 7, settings, progress=False)
    outcomes, steps = PINNED[cell]
    assert res.outcomes.tolist() == outcomes
    assert res.steps.tolist() == steps
