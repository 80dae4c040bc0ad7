"""Executors: a local Ray cluster gives LocalExecutor's cells exactly, every socket its
processes listen on is on 127.0.0.1, and it is gone once the executor closes."""

from __future__ import annotations

import importlib.util
import socket
import sys

import pytest
import torch

from ldmg.harness.cells import Cell, run_cells
from ldmg.harness.executors import RayExecutor, _is_loopback

needs_ray = pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="ray is not installed (pip install 'ldmg[ray]')",
)
LOOPBACK_IPS = {"127.0.0.1", "::ffff:127.0.0.1", "::1"}
CELLS = [
    Cell(
        f"cube_blockade-{m}",
        {
            "layout": "cube_blockade",
            "method": m,
            "runs": 4,
            "seed": 0,
            "settings": {"horizon": 30, "substeps": 1},
        },
    )
    for m in ("none", "ldmg")
]


def test_missing_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'ldmg\[ray\]'"):
        RayExecutor(1)


def test_ray_imported_too_early_is_refused_before_it_starts(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", object())  # imported, without the variable
    monkeypatch.delenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", raising=False)
    with pytest.raises(RuntimeError, match="RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0"):
        RayExecutor(1)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="workers must be >= 1"):
        RayExecutor(0)
    with pytest.raises(ValueError, match="threads_per_worker must be >= 1"):
        RayExecutor(1, threads_per_worker=0)


def test_loopback_addresses():
    assert _is_loopback(None)
    assert _is_loopback("127.0.0.1:6379")
    assert _is_loopback("localhost:6379")
    assert _is_loopback("[::1]:6379")
    assert not _is_loopback("10.0.0.5:6379")
    assert not _is_loopback("head.cluster:6379")


def _listeners() -> dict[tuple[str, int], str]:
    """(ip, port) -> process name for every listening TCP or bound UDP socket of this
    process and its descendants (the cluster it started)."""
    import psutil

    me = psutil.Process()
    found = {}
    for p in [me, *me.children(recursive=True)]:
        try:
            name, conns = p.name(), p.net_connections(kind="inet")
        except psutil.NoSuchProcess:
            continue
        for c in conns:
            if c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_DGRAM and not c.raddr):
                found[(c.laddr.ip, c.laddr.port)] = name
    return found


def _without_wall_time(cells: list[dict]) -> list[dict]:
    """The cells without what says when and where they ran (wall time, environment)."""
    for c in cells:
        assert c["environment"]["torch"] == torch.__version__  # recorded in the worker
    return [{k: v for k, v in c.items() if k not in ("wall_s", "environment")} for c in cells]


@needs_ray
@pytest.mark.slow
def test_ray_gives_the_local_cells_and_listens_on_loopback_only(tmp_path):
    import psutil

    from ldmg.benchmarks.cubetouch.evaluation.rollout import run_cell_spec

    local, _ = run_cells(CELLS, run_cell_spec, tmp_path / "local")
    # Children that predate the cluster (e.g. multiprocessing's resource tracker, started by
    # an earlier test's process pool) are not Ray's.
    before = {q.pid for q in psutil.Process().children(recursive=True)}
    with RayExecutor(workers=2) as ex:
        listening = _listeners()
        remote, complete = run_cells(CELLS, run_cell_spec, tmp_path / "ray", executor=ex)
        listening |= _listeners()  # the workers' servers too
    assert complete
    assert _without_wall_time(remote) == _without_wall_time(local)
    assert {"gcs_server", "raylet"} <= set(listening.values()), listening
    beyond = {addr: name for addr, name in listening.items() if addr[0] not in LOOPBACK_IPS}
    assert not beyond, f"Ray listens beyond loopback: {beyond}"
    ours = [q for q in psutil.Process().children(recursive=True) if q.pid not in before]
    _, alive = psutil.wait_procs(ours, timeout=30)
    assert not alive, f"left running after close: {[p.name() for p in alive]}"


@needs_ray
@pytest.mark.slow
def test_ldmg_eval_on_ray_gives_the_local_counts_and_resumes(tmp_path):
    import json

    from ldmg import cli

    argv = ["cubes", "eval", "--layout", "cube_blockade", "--methods", "none,ldmg", "--runs", "3"]
    argv += ["--horizon", "25", "--substeps", "1", "--threads", "1", "--no-progress"]
    assert cli.main([*argv, "--out", str(tmp_path / "local")]) == 0
    ray_argv = [*argv, "--executor", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]
    assert cli.main(ray_argv) == 0
    local = json.loads((tmp_path / "local" / "results.json").read_text())["cells"]
    remote = json.loads((tmp_path / "ray" / "results.json").read_text())["cells"]
    for a, b in zip(local, remote, strict=True):
        assert (a["layout"], a["method"], a["counts"]) == (b["layout"], b["method"], b["counts"])
        assert a["mean_steps"] == b["mean_steps"]
    assert len(list((tmp_path / "ray" / "cells").glob("*.json"))) == 2


def _counts(cells: list[dict]) -> list[tuple]:
    keys = ("layout", "method", "counts", "mean_steps")
    return sorted(tuple(str(c.get(k)) for k in (*keys, "mode", "sigma")) for c in cells)


@needs_ray
@pytest.mark.slow
def test_study_on_ray_gives_the_local_cells(tmp_path):
    import json

    from ldmg.studies import latent as study

    argv = ["--runs", "2", "--horizon", "15", "--part", "main", "--modes", "classifier"]
    argv += ["--methods", "none,ldmg", "--layouts", "cube_blockade", "--no-progress"]
    argv += ["--no-figure"]
    assert study.main([*argv, "--out", str(tmp_path / "local")]) == 0
    ray_argv = [*argv, "--executor", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]
    assert study.main(ray_argv) == 0
    local, remote = (
        json.loads((tmp_path / d / "results.json").read_text())["cells"] for d in ("local", "ray")
    )
    assert len(local) == 2 and _counts(local) == _counts(remote)
    assert _without_wall_time(remote) == _without_wall_time(local)  # diagnostics too


@needs_ray
@pytest.mark.slow
def test_reproduce_on_ray_gives_the_local_cells(tmp_path, monkeypatch):
    """Table I with 1 run per cell and 15 control steps (the settings travel in each cell's
    spec, so the Ray workers run them too)."""
    import json

    from ldmg import cli
    from ldmg.benchmarks.cubetouch.evaluation import reproduce as cli_reproduce
    from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings

    short = {"horizon": 15, "substeps": 1}
    monkeypatch.setattr(cli_reproduce, "EvalSettings", lambda **kw: EvalSettings(**{**short, **kw}))
    argv = ["cubes", "reproduce", "--runs", "1", "--no-figures", "--no-progress", "--threads", "1"]
    assert cli.main([*argv, "--out", str(tmp_path / "local")]) == 0
    ray_argv = [*argv, "--executor", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]
    assert cli.main(ray_argv) == 0
    local, remote = (
        json.loads((tmp_path / d / "results.json").read_text()) for d in ("local", "ray")
    )
    assert local["config"]["settings"]["horizon"] == 15 and len(local["cells"]) == 8
    assert _counts(local["cells"]) == _counts(remote["cells"])
    assert (tmp_path / "ray" / "table1.md").read_text().count("|") > 0
