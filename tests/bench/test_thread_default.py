"""The evaluation commands' thread default (issue 32): one torch thread unless --threads says
otherwise, since torch's own default (a thread per core) spins at its barriers on shared
cores; and the claim that makes the default safe to change: the thread count does not
change what is computed (the denoiser's output bit for bit, a cell's episodes)."""

from __future__ import annotations

import json

import pytest
import torch

from ldmg import cli
from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
from ldmg.models import default_classifier_path, default_policy_path, load_classifier, load_policy


@pytest.fixture(scope="module")
def models():
    return load_policy(default_policy_path()), load_classifier(default_classifier_path())


def _threads(n, fn):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        return fn()
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("b", [1, 64])
def test_the_denoiser_is_bit_identical_on_one_and_two_threads(models, b):
    policy = models[0]
    g = torch.Generator().manual_seed(b)
    x = torch.randn(b, 16, 2, generator=g)
    k = torch.randint(0, 100, (b,), generator=g)
    cond = policy.make_cond(torch.rand(b, 2, 10, generator=g) * 2 - 1)

    def call():
        with torch.no_grad():
            return policy.denoise(x, k, cond)

    assert torch.equal(_threads(1, call), _threads(2, call))


@pytest.mark.slow
def test_a_guided_cell_gives_the_same_episodes_on_one_and_two_threads(models):
    s = EvalSettings(horizon=30)

    def cell():
        return run_cell(*models, "cube_blockade", "ldmg", 3, 3, s, progress=False)

    one, two = _threads(1, cell), _threads(2, cell)
    assert one.outcomes.tolist() == two.outcomes.tolist()
    assert one.steps.tolist() == two.steps.tolist()


def test_eval_runs_on_one_thread_by_default(tmp_path):
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--methods", "none", "--runs", "1"]
    argv += ["--horizon", "4", "--substeps", "1", "--out", str(tmp_path), "--no-progress"]
    assert _threads(2, lambda: (cli.main(argv), torch.get_num_threads())) == (0, 1)
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"]["environment"]["torch_threads"] == 1
    argv[argv.index("--out") + 1] = str(tmp_path / "two")
    assert _threads(1, lambda: (cli.main([*argv, "--threads", "2"]), torch.get_num_threads())) == (
        0,
        2,
    )
