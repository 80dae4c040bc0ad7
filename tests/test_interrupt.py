"""Interrupted commands resume to the results of an uninterrupted run: ``ldmg cubes eval``
(SIGINT: Ctrl-C, and SIGKILL) keeps every finished cell, ``ldmg cubes collect`` (SIGKILL)
every finished shard."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ldmg import cli

SRC = str(Path(__file__).resolve().parent.parent / "src")


def _start(argv: list[str], cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    # Ctrl-C enabled as in a terminal (a test runner started in the background inherits
    # SIGINT ignored, and Python then keeps it ignored).
    code = (
        "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
        "from ldmg.cli import main; sys.exit(main())"
    )
    return subprocess.Popen(
        [sys.executable, "-c", code, *argv], cwd=cwd, env=env, stderr=subprocess.PIPE, text=True
    )


def _wait_for(proc: subprocess.Popen, ready, timeout_s: float = 240.0) -> bool:
    """Wait until ``ready()`` (True) or the process ends (False)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if ready():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("the command neither got ready nor ended")


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory):
    from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
    from ldmg.models.io import save_checkpoint
    from ldmg.models.policy import DiffusionPolicy, PolicyConfig

    root = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    pcfg = PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)
    ccfg = ClassifierConfig(hidden_dim=16, n_layers=1)
    save_checkpoint(root / "policy", DiffusionPolicy(pcfg), pcfg)
    save_checkpoint(root / "classifier", NoisyChunkClassifier(ccfg), ccfg)
    return root


def _eval_argv(ckpt: Path, out: Path) -> list[str]:
    return [
        "cubes", "eval", "--layout", "cube_blockade", "--layout", "diagonal",
        "--methods", "none,ldmg,additive", "--runs", "2", "--horizon", "40", "--substeps", "1",
        "--policy", str(ckpt / "policy"), "--classifier", str(ckpt / "classifier"),
        "--threads", "1", "--no-progress", "--out", str(out),
    ]  # fmt: skip


def _cells(out: Path) -> list[dict]:
    drop = ("wall_s", "environment")
    cells = json.loads((out / "results.json").read_text())["cells"]
    return [{k: v for k, v in c.items() if k not in drop} for c in cells]


@pytest.fixture(scope="module")
def reference(tiny_checkpoints, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "out"
    assert cli.main(_eval_argv(tiny_checkpoints, out)) == 0
    return _cells(out)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_eval_interrupted_resumes_to_the_same_results(tiny_checkpoints, reference, tmp_path, sig):
    out = tmp_path / "out"
    proc = _start(_eval_argv(tiny_checkpoints, out), tmp_path)
    interrupted = _wait_for(proc, lambda: len(list((out / "cells").glob("*.json"))) >= 1)
    assert interrupted, "the command ended before its first cell was written"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    kept = sorted(p.name for p in (out / "cells").glob("*.json"))
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    if sig == signal.SIGINT:
        assert err.strip().splitlines()[-1].endswith("rerun to resume)"), err
    assert 1 <= len(kept) < 6 and not (out / "results.json").exists()
    assert cli.main(_eval_argv(tiny_checkpoints, out)) == 0  # resumes
    assert _cells(out) == reference


def test_collect_killed_resumes_to_the_same_store(tmp_path):
    from ldmg.harness.shards import read_replay_store

    argv = ["cubes", "collect", "--episodes", "48", "--shard-size", "4", "--workers", "1"]
    argv += ["--no-progress", "--paths-png", ""]
    ref = tmp_path / "ref.zarr"
    assert cli.main([*argv, "--out", str(ref)]) == 0
    out = tmp_path / "s.zarr"
    proc = _start([*argv, "--out", str(out)], tmp_path)
    shard = out.with_name("s.zarr.shards") / "shard_00001.npz"
    assert _wait_for(proc, shard.exists), "the collection ended before its second shard"
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=120)
    assert not out.exists()  # killed before the store was assembled
    assert cli.main([*argv, "--out", str(out)]) == 0
    a, b = read_replay_store(ref), read_replay_store(out)
    for part in ("data", "meta"):
        assert a[part].keys() == b[part].keys()
        for k in a[part]:
            assert np.array_equal(a[part][k], b[part][k]), (part, k)
    assert not out.with_name("s.zarr.shards").exists()
