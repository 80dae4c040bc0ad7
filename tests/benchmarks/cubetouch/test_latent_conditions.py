"""Guidance conditions: every frame kept for cube c is a frame in which a demo touched c."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ldmg import cli
from ldmg.benchmarks.cubetouch.data.expert import box_distance
from ldmg.benchmarks.cubetouch.scorers.latent.conditions import (
    ConditionSet,
    build_conditions,
    distance_table,
)
from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig, ObservationEncoder
from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS, CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout


@pytest.fixture(scope="module")
def blockade():
    return build_conditions("cube_blockade", n=6, seed=0)


@pytest.mark.parametrize("layout", ["cube_blockade", "diagonal", "late_decision"])
def test_frames_of_each_outcome_touch_that_cube(layout):
    cs = build_conditions(layout, n=6, seed=1)
    assert cs.outcomes == CUBE_NAMES
    lay = get_layout(layout)
    for c in CUBE_NAMES:
        st = cs.states[c]
        assert st["agent_pos"].shape == (6, 2) and st["cube_pos"].shape == (6, 4, 2)
        assert cs.stats[c]["kept"] == 6 and cs.stats[c]["tried"] >= 6
        ci = CUBE_NAMES.index(c)
        for i in range(6):
            d = box_distance(st["agent_pos"][i][None], st["cube_pos"][i], st["cube_angle"][i])[0]
            assert d[ci] <= AGENT_RADIUS + 1e-6, (c, i, d)  # in contact with c
            assert np.delete(d, ci).min() > AGENT_RADIUS, (c, i, d)  # with no other cube
        # drawn from the layout: cube positions within its jitter of the nominal slots
        if not lay.shuffle:
            nominal = np.array([p.xy for p in lay.cubes])
            jitter = np.array([p.jitter for p in lay.cubes])
            others = [j for j in range(4) if j != ci]  # the touched cube may be nudged
            dev = np.abs(st["cube_pos"][:, others] - nominal[others])
            assert np.all(dev <= jitter[others] + 1e-6)
        assert all(s >= 8 for s in cs.steps[c])  # kept demos touch at step 8 or later


def test_deterministic_subsets_and_json_round_trip(blockade, tmp_path):
    again = build_conditions("cube_blockade", n=6, seed=0)
    for c in CUBE_NAMES:
        for k in ("agent_pos", "cube_pos", "cube_angle"):
            np.testing.assert_array_equal(again.states[c][k], blockade.states[c][k])
    other = build_conditions("cube_blockade", n=6, seed=1)
    assert not np.array_equal(
        other.states["blue"]["agent_pos"], blockade.states["blue"]["agent_pos"]
    )
    only = build_conditions("cube_blockade", outcomes=["red"], n=6, seed=0)
    assert only.outcomes == ("red",)
    np.testing.assert_array_equal(
        only.states["red"]["agent_pos"], blockade.states["red"]["agent_pos"]
    )
    path = blockade.save(tmp_path / "c.json")
    loaded = ConditionSet.load(path)
    assert loaded.outcomes == blockade.outcomes and loaded.stats == blockade.stats
    for c in CUBE_NAMES:
        np.testing.assert_array_equal(loaded.states[c]["cube_pos"], blockade.states[c]["cube_pos"])
    # the same placement with another goal matches; another placement does not
    assert loaded.matches(get_layout("cube_blockade").with_goal("red"))
    assert not loaded.matches(get_layout("diagonal"))
    with pytest.raises(ValueError, match="subset"):
        build_conditions("cube_blockade", outcomes=["purple"], n=2)
    with pytest.raises(KeyError, match="no frames of 'blue'"):
        only.embed(ObservationEncoder(EncoderConfig(phi="state", latent_dim=10)), ["blue"])


def test_embeddings_and_distance_table(blockade):
    enc = ObservationEncoder(EncoderConfig(phi="state", latent_dim=10))
    emb = blockade.embed(enc)
    assert set(emb) == set(CUBE_NAMES) and emb["red"].shape == (6, 10)
    table = distance_table(emb)
    za, zb = emb["blue"].double(), emb["red"].double()
    assert table["blue"]["red"] == pytest.approx(float(torch.cdist(za, zb).pow(2).mean()))
    within = torch.cdist(za, za).pow(2)
    assert table["blue"]["blue"] == pytest.approx(float(within.sum() / 30))


def test_cli(tmp_path, capsys):
    out, png = tmp_path / "c.json", tmp_path / "c.png"
    args = ["cubes", "conditions", "--layout", "diagonal", "--outcome", "blue", "--outcome", "red"]
    assert cli.main([*args, "--n", "3", "--out", str(out), "--png", str(png)]) == 0
    d = json.loads(out.read_text())
    assert d["format"] == "ldmg-conditions" and set(d["outcomes"]) == {"blue", "red"}
    assert png.stat().st_size > 0
    assert "blue: 3 frames" in capsys.readouterr().out
    assert cli.main(["cubes", "conditions", "--layout", "nowhere", "--out", str(out)]) == 2
    assert cli.main(["cubes", "conditions", "--layout", "diagonal", "--n", "0"]) == 2
