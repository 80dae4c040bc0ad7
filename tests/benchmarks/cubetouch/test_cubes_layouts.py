"""Layouts: built-ins, sampling rules, JSON files and their validation errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldmg.benchmarks.cubetouch.sim.constants import AGENT_MARGIN, CUBE_MARGIN, WORLD
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS, Layout, get_layout, layout_from_dict

EXAMPLE = {
    "name": "my_layout",
    "agent": {"xy": [450, 250], "jitter": 60},
    "cubes": {
        "blue": {"xy": [60, 250], "jitter": 60},
        "red": {"xy": [320, 250], "jitter": 60},
        "green": {"xy": [320, 450], "jitter": 60},
        "yellow": {"xy": [320, 60], "jitter": 60},
    },
    "target": "blue",
    "avoid": ["red", "green", "yellow"],
}


def test_builtins():
    assert {"random", "cube_blockade", "early_decision", "late_decision", "diagonal"} <= set(
        LAYOUTS
    )
    for layout in LAYOUTS.values():
        assert isinstance(layout, Layout)
        assert layout.target == "blue" and layout.avoid == ("red", "green", "yellow")
    d = LAYOUTS["diagonal"]
    assert d.agent.xy == (450, 450) and d.agent.jitter == (30, 30)
    assert [c.xy for c in d.cubes] == [(70, 70), (260, 260), (200, 400), (400, 200)]
    assert LAYOUTS["early_decision"].shuffle and LAYOUTS["late_decision"].shuffle
    assert LAYOUTS["late_decision"].cubes[0].jitter == (0, 25)
    assert LAYOUTS["late_decision"].cubes[2].jitter == (25, 0)
    with pytest.raises(ValueError, match="unknown layout"):
        get_layout("nope")


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_samples_are_valid(name):
    layout = LAYOUTS[name]
    rng = np.random.default_rng(0)
    for _ in range(40):
        agent, cubes, angles = layout.sample(rng)
        assert agent.shape == (2,) and cubes.shape == (4, 2) and angles.shape == (4,)
        assert np.all((angles >= -np.pi) & (angles < np.pi))
        assert np.all((agent >= AGENT_MARGIN) & (agent <= WORLD - AGENT_MARGIN))
        assert np.all((cubes >= CUBE_MARGIN) & (cubes <= WORLD - CUBE_MARGIN))
        assert np.linalg.norm(cubes - agent, axis=1).min() > 48.3
        d = np.linalg.norm(cubes[:, None] - cubes[None], axis=-1)[np.triu_indices(4, 1)]
        assert d.min() >= 56.5


def test_random_layout_rule():
    rng = np.random.default_rng(1)
    for _ in range(50):
        agent, cubes, _ = LAYOUTS["random"].sample(rng)
        pts = np.vstack([agent, cubes])
        assert np.all(pts == np.round(pts)) and pts.min() >= 40 and pts.max() < 470
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)[np.triu_indices(5, 1)]
        assert d.min() >= 60


def test_shuffle_moves_cubes_between_slots():
    rng = np.random.default_rng(2)
    quadrants = set()
    for _ in range(40):
        _, cubes, _ = LAYOUTS["early_decision"].sample(rng)
        quadrants.add((cubes[0, 0] > 256, cubes[0, 1] > 256))  # where Blue went
    assert len(quadrants) == 4
    # Without shuffle Blue stays in its own region.
    for _ in range(20):
        _, cubes, _ = LAYOUTS["cube_blockade"].sample(rng)
        assert cubes[0, 0] <= 120


def test_sampling_is_deterministic():
    a = LAYOUTS["late_decision"].sample(np.random.default_rng(5))
    b = LAYOUTS["late_decision"].sample(np.random.default_rng(5))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_json_file_round_trip(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps(EXAMPLE))
    layout = get_layout(str(path))
    assert layout.name == "my_layout" and layout.target == "blue"
    assert layout.cubes[1].xy == (320, 250) and layout.agent.jitter == (60, 60)
    # Defaults: target blue, avoid the other three; name from the file stem.
    minimal = {k: v for k, v in EXAMPLE.items() if k in ("agent", "cubes")}
    (tmp_path / "minimal.json").write_text(json.dumps(minimal))
    m = get_layout(tmp_path / "minimal.json")
    assert m.name == "minimal" and m.target == "blue" and m.avoid == ("red", "green", "yellow")
    # to_dict round-trips.
    again = layout_from_dict(LAYOUTS["late_decision"].to_dict())
    assert again == LAYOUTS["late_decision"]
    red_goal = layout_from_dict({**EXAMPLE, "target": "red", "avoid": ["blue"]})
    assert red_goal.target_index == 1 and red_goal.avoid_indices == (0,)


def _with(**changes):
    d = json.loads(json.dumps(EXAMPLE))
    for path, value in changes.items():
        keys = path.split("__")
        node = d
        for k in keys[:-1]:
            node = node[k]
        if value is _DELETE:
            del node[keys[-1]]
        else:
            node[keys[-1]] = value
    return d


_DELETE = object()


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"cubes__green": _DELETE}, r"cubes\.green: missing"),
        ({"cubes__purple": {"xy": [200, 200]}}, r"cubes\.purple: unknown colour"),
        ({"cubes__red__xy": [600, 250]}, r"cubes\.red\.xy: .*outside the arena"),
        ({"cubes__red__xy": [10, 250]}, r"cubes\.red\.xy: .*outside the arena"),
        ({"agent__xy": [-5, 250]}, r"agent\.xy: .*outside the arena"),
        ({"cubes__red__xy": [80, 260]}, r"cubes\.red: overlaps cubes\.blue"),
        ({"agent__xy": [330, 270]}, r"agent: overlaps cubes\.red"),
        ({"cubes__red__jitter": -3}, r"cubes\.red\.jitter"),
        ({"agent__jitter": "lots"}, r"agent\.jitter"),
        ({"cubes__blue__xy": [60]}, r"cubes\.blue\.xy: expected two"),
        ({"cubes__blue__xyz": [1, 2]}, r"cubes\.blue\.xyz: unknown key"),
        ({"target": "purple"}, r"target: unknown colour"),
        ({"avoid": ["red", "pink"]}, r"avoid: unknown colour"),
        ({"avoid": ["blue"]}, r"avoid: contains the target"),
        ({"avoid": ["red", "red"]}, r"avoid: lists a colour twice"),
        ({"shuffle": "yes"}, r"shuffle: expected true or false"),
        ({"agent": _DELETE}, r"agent: missing"),
        ({"colour": "x"}, r"colour: unknown key"),
    ],
)
def test_validation_errors_name_the_field(tmp_path, changes, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(_with(**changes)))
    with pytest.raises(ValueError, match=field) as info:
        get_layout(path)
    assert str(path) in str(info.value)


def test_not_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        get_layout(path)
    with pytest.raises(ValueError, match="cannot read"):
        get_layout(tmp_path / "absent.json")
