"""The latent study: its cells, the diagnostics summary, and a tiny run of the command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldmg.studies import latent as study


def test_cells_share_none_and_cover_every_mode() -> None:
    cells = study.study_cells("main")
    nones = [c for c in cells if c.method == "none"]
    assert len(nones) == len(study.LAYOUTS)  # once per layout, not once per mode
    guided = [c for c in cells if c.method != "none"]
    assert len(guided) == len(study.MODES) * len(study.GUIDED) * len(study.LAYOUTS)
    assert len({c.slug for c in cells}) == len(cells)
    sweep = study.study_cells("sigma")
    assert {c.mode for c in sweep} == {study.SWEEP_MODE}
    assert sorted({c.sigma for c in sweep}) == sorted(study.SWEEP_SIGMAS)
    assert len(sweep) == len(study.SWEEP_SIGMAS) * len(study.LAYOUTS) * len(study.SWEEP_METHODS)
    with pytest.raises(ValueError, match="part"):
        study.study_cells("everything")
    with pytest.raises(ValueError, match="mode"):
        study.StudyCell("pixels", 0.1, "diagonal", "ldmg")
    with pytest.raises(ValueError, match="sigma"):
        study.StudyCell("image_path", 0.0, "diagonal", "ldmg")


def test_summary_picks_the_nearest_obstacle() -> None:
    # Three calls, two obstacles: the nearest is the one with the smaller d_j.
    dist = np.array([[0.1, 5.0], [3.0, 0.2], [1.0, 2.0]])
    cos_fn = np.array([[-0.9, 0.8], [0.9, 0.3], [0.5, -1.0]])
    diag = {
        "dist": dist,
        "cos_f_n": cos_fn,
        "cos_f_fneg": np.array([-0.9, 0.0, 0.9]),
        "f_norm": np.array([1.0, 2.0, 4.0]),
        "fneg_norm": np.array([0.5, 1.0, 1.0]),
    }
    s = study.summarize_diagnostics(diag)
    assert s["rows"] == 3
    assert sum(s["cos_f_n_nearest_hist"]) == 3
    # nearest cosines: -0.9, 0.3, 0.5 -> one of three toward its obstacle
    assert s["toward_nearest_share"] == pytest.approx(1 / 3)
    assert s["cos_f_n_nearest_q"][2] == pytest.approx(0.3)
    edges = np.linspace(-1, 1, study.HIST_BINS + 1)
    want = np.histogram([-0.9, 0.3, 0.5], bins=edges)[0].tolist()
    assert s["cos_f_n_nearest_hist"] == want
    assert s["opposed_share"] == pytest.approx(1 / 3)
    assert s["fneg_over_f_q"][2] == pytest.approx(0.5)
    assert study.summarize_diagnostics(None) is None


def test_tiny_study_run_writes_cells_table_and_figure(tmp_path) -> None:
    out = tmp_path / "latent"
    argv = [
        "--runs", "2", "--horizon", "15", "--out", str(out), "--part", "main",
        "--modes", "classifier,state_endpoint", "--methods", "none,ldmg",
        "--layouts", "cube_blockade", "--no-progress",
    ]  # fmt: skip
    assert study.main(argv) == 0
    files = sorted(p.name for p in (out / "cells").glob("*.json"))
    assert len(files) == 3  # none once, ldmg per mode
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["complete"] is True
    for c in res["cells"]:
        assert sum(c["counts"].values()) == 2
        if c["method"] == "none":
            assert c["diagnostics"] is None
        else:
            d = c["diagnostics"]
            assert d["rows"] > 0 and sum(d["cos_f_n_nearest_hist"]) <= d["rows"]
            assert 0.0 <= d["toward_nearest_share"] <= 1.0
    latent = next(c for c in res["cells"] if c["mode"] == "state_endpoint")
    assert latent["scorer"]["kind"] == "latent" and latent["scorer"]["phi"] == "state"
    table = (out / "table.md").read_text()
    assert "| state_endpoint | LDMG |" in table and "| classifier | LDMG |" in table
    assert (out / "cos_f_n.png").stat().st_size > 0
    # a second invocation finds every cell done and only assembles
    mtime = (out / "cells" / files[0]).stat().st_mtime
    assert study.main(argv) == 0
    assert (out / "cells" / files[0]).stat().st_mtime == mtime
