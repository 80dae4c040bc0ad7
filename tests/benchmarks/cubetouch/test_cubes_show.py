"""``ldmg cubes show``: a picture per layout, errors for bad layouts."""

from __future__ import annotations

import json

import pytest

from ldmg.benchmarks.cubetouch.figures import show
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS


@pytest.mark.parametrize("name", sorted(LAYOUTS))
def test_draw_layout(tmp_path, name):
    out = tmp_path / f"{name}.png"
    show.draw_layout(name, out, draws=3, seed=0)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_main(tmp_path, capsys):
    out = str(tmp_path / "l.png")
    args = show.parse(["--layout", "cube_blockade", "--out", out, "--draws", "2"])
    assert show.run(args) == 0 and (tmp_path / "l.png").exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"agent": {"xy": [100, 100]}, "cubes": {}}))
    args = show.parse(["--layout", str(bad), "--out", str(tmp_path / "b.png")])
    assert show.run(args) == 2
    assert "cubes.blue: missing" in capsys.readouterr().err
