"""``ldmg cubes collect --backend vector``: the same demonstrations as the pymunk backend."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from ldmg.benchmarks.cubetouch.data import collect as collect_mod
from ldmg.benchmarks.cubetouch.data.collect import collect
from ldmg.benchmarks.cubetouch.data.collect_vector import plan
from ldmg.benchmarks.cubetouch.data.expert import BezierExpert
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS


def _store(path) -> dict[str, np.ndarray]:
    root = zarr.open_group(str(path), mode="r")
    return {f"{g}/{k}": np.asarray(a[:]) for g in ("data", "meta") for k, a in root[g].arrays()}


@pytest.mark.parametrize("protocol", ["ldmg", "dynaguide"])
def test_vector_backend_collects_the_same_store(tmp_path, protocol):
    # 44 episodes in shards of 8: six lanes, the last one half as long. Under `dynaguide`
    # the expert, the contact rule, the layout draws and the demo schedule all differ.
    stores, stats = {}, {}
    for backend, workers in (("pymunk", 1), ("vector", 1)):
        out = tmp_path / f"{backend}.zarr"
        stats[backend] = collect(
            out,
            44,
            seed=1,
            workers=workers,
            shard_size=8,
            progress=False,
            paths_png=None,
            backend=backend,
            protocol=protocol,
        )
        stores[backend] = _store(out)
    a, b = stores["pymunk"], stores["vector"]
    assert sorted(a) == sorted(b) and "data/action" in a and "meta/waypoint" in a
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    for k in (
        "steps",
        "layouts_drawn",
        "layouts_dropped",
        "first_attempts",
        "outcome_ok",
        "outcome_wrong_cube",
        "outcome_too_early",
        "unchecked_plans",
    ):
        assert stats["pymunk"][k] == stats["vector"][k], k
    # Retries happened, so the lanes' generators were rewound after runs of several lengths.
    assert stats["vector"]["first_attempts"] > stats["vector"]["first_attempt_successes"]


def test_plan_equals_the_experts_plan():
    expert = BezierExpert()
    draw = np.random.default_rng(0)
    tries = set()
    for i in range(120):
        agent, cubes, angles = LAYOUTS["random"].sample(draw)
        state = {"agent_pos": agent, "cube_pos": cubes, "cube_angle": angles}
        r1, r2 = np.random.default_rng(i), np.random.default_rng(i)
        r1.integers(0, 10), r2.integers(0, 10)  # a buffered 32-bit half must survive too
        p1, p2 = expert.plan(state, i % 4, r1), plan(expert, state, i % 4, r2)
        np.testing.assert_array_equal(p1.points, p2.points)
        assert (p1.tries, p1.checked) == (p2.tries, p2.checked)
        assert (p1.waypoint is None) == (p2.waypoint is None)
        if p1.waypoint is not None:
            np.testing.assert_array_equal(p1.waypoint, p2.waypoint)
        assert r1.bit_generator.state == r2.bit_generator.state
        tries.add(p1.tries)
    assert max(tries) > 16  # more than one chunk of tries was needed somewhere


def test_backend_argument():
    assert collect_mod.parse([]).backend == "pymunk"
    assert collect_mod.parse(["--backend", "vector"]).backend == "vector"
    with pytest.raises(ValueError, match=r"--backend: expected one of \('pymunk', 'vector'\)"):
        collect("unused.zarr", 8, backend="gpu", progress=False)
