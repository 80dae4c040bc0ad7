"""Counts pinned before the harness redesign: the same seed must keep giving the same
episodes (shipped policy and classifier), on both CubeTouch backends.

These short cells give the same episodes on torch's AVX2, AVX512 and DEFAULT CPU kernels
(measured on an AVX512 Xeon and on an AVX2 EPYC, the latter also forced to DEFAULT); a
200-run cell can differ by a few runs between kernel paths (README, "Same seed, same
counts, on the same kernels")."""

from __future__ import annotations

import pytest

from ldmg.cubes.evaluation.rollout import EvalSettings, run_cell
from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
)

# Measured with the code of commit 328d3fe (before the redesign), 6 runs, seed 7.
PINNED = {
    ("cube_blockade", "ldmg", EvalSettings(horizon=60)): (
        [-1, -1, 1, 3, -1, 1],
        [60, 60, 16, 23, 60, 8],
    ),
    ("diagonal", "additive", EvalSettings(horizon=60, batch=3)): (
        [-1, -1, 1, -1, -1, -1],
        [60, 60, 42, 60, 60, 60],
    ),
    ("cube_blockade", "none", EvalSettings(horizon=40, repeat="renoise")): (
        [-1, -1, -1, -1, -1, 1],
        [40, 40, 40, 40, 40, 9],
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
