"""The geometry studies (ldmg.studies.sensitivity) on tiny untrained models and tiny grids:
the sweep's resumable cells and figures, the zero perturbation being the unperturbed scorer
exactly, the oracle's angle to itself being 0, and the scale picker."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
from ldmg.benchmarks.cubetouch.scorers.oracle import OracleScorerFactory
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.policy import DiffusionPolicy, PolicyConfig
from ldmg.studies.sensitivity import angles, cells, oracle_table, scale, sweep

SETTINGS = EvalSettings(substeps=1, horizon=20)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, n_layers=1)).eval()
    return policy, clf


@pytest.fixture
def patched(tiny, monkeypatch):
    """The commands' model loaders return the tiny models."""
    policy, clf = tiny
    monkeypatch.setattr(cells, "load_policy_once", lambda path=None: policy)
    monkeypatch.setattr(cells, "load_classifier_once", lambda path=None: clf)
    monkeypatch.setattr(angles, "load_policy_once", lambda path=None: policy)
    monkeypatch.setattr(angles, "load_classifier_once", lambda path=None: clf)
    return policy, clf


def test_designed_layouts_are_built_in():
    for name in ("obstacle_on_line", "two_in_a_row", "wall_of_three"):
        lay = LAYOUTS[name]
        assert lay.target == "blue" and lay.avoid == ("red", "green", "yellow")
    a, cubes, _ = LAYOUTS["wall_of_three"].sample(np.random.default_rng(0))
    assert np.ptp(cubes[1:, 0]) <= 10  # the wall is vertical, between agent and goal
    assert cubes[0, 0] < cubes[1:, 0].min() < a[0]


def _cell_outcome(policy, factory, method="ldmg", layout="diagonal"):
    res = run_cell(
        policy, None, layout, method, 3, 0, SETTINGS, False, True, scorer_factory=factory
    )
    return res.outcomes, res.steps, res.trajectories


def test_zero_perturbation_is_the_unperturbed_scorer_exactly(tiny):
    policy, _ = tiny
    oracle = OracleScorerFactory(policy)
    base = _cell_outcome(policy, oracle)
    zero = _cell_outcome(policy, cells.PerturbedFactory(oracle, 0.0, 0.0, seed=7))
    np.testing.assert_array_equal(base[0], zero[0])
    np.testing.assert_array_equal(base[1], zero[1])
    for a, b in zip(base[2], zero[2], strict=True):
        np.testing.assert_array_equal(a, b)
    # A real perturbation changes the rollouts (the test above can fail) ...
    turned = _cell_outcome(policy, cells.PerturbedFactory(oracle, 90.0, 0.0, seed=7))
    assert any(
        a.shape != b.shape or not np.array_equal(a, b)
        for a, b in zip(base[2], turned[2], strict=True)
    )
    # ... except for a rule that reads no obstacle geometry (why the sweep runs it once).
    pos = _cell_outcome(policy, oracle, "positive")
    pos_turned = _cell_outcome(policy, cells.PerturbedFactory(oracle, 90.0, 2.0, 3), "positive")
    for a, b in zip(pos[2], pos_turned[2], strict=True):
        np.testing.assert_array_equal(a, b)


def _sweep_args(out):
    return [
        "--out",
        str(out),
        "--layouts",
        "diagonal",
        "--methods",
        "none,ldmg",
        "--angles",
        "0,40",
        "--noise",
        "0,1",
        "--runs",
        "2",
        "--horizon",
        "6",
        "--substeps",
        "1",
        "--no-progress",
    ]


def test_sweep_writes_resumable_cells_and_figures(patched, tmp_path, monkeypatch):
    cmd = sweep.parse(_sweep_args(tmp_path))
    keys = [c.key for c in sweep.sweep_cells(cmd)]
    # none once; ldmg at (0, 0), theta 40 and sigma 1
    assert keys == [
        "diagonal__none__a0__n0",
        "diagonal__ldmg__a0__n0",
        "diagonal__ldmg__a40__n0",
        "diagonal__ldmg__a0__n1",
    ]
    assert sweep.run(cmd) == 0
    for k in keys:
        assert (tmp_path / "cells" / f"{k}.json").is_file()
    for fig in ("sensitivity_angle.png", "sensitivity_noise.png"):
        assert (tmp_path / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["config"]["cells_done"] == 4
    c40 = next(c for c in res["cells"] if c["spec"]["perturb"]["angle_deg"] == 40)
    assert c40["scorer"]["kind"] == "oracle" and c40["scorer"]["perturb"]["angle_deg"] == 40
    assert "theta 40, sigma 0" in (tmp_path / "table.md").read_text()
    # A second call reruns nothing: the finished cells are kept.
    calls = []
    monkeypatch.setattr(sweep, "run_study_cell", lambda spec: calls.append(spec) or {})
    stamp = {k: (tmp_path / "cells" / f"{k}.json").stat().st_mtime_ns for k in keys}
    assert sweep.run(cmd) == 0
    assert calls == []
    assert stamp == {k: (tmp_path / "cells" / f"{k}.json").stat().st_mtime_ns for k in keys}
    # A cell whose spec changed (more runs) is rerun.
    cmd3 = sweep.parse([*_sweep_args(tmp_path), "--runs", "3", "--methods", "none"])
    monkeypatch.undo()
    monkeypatch.setattr(cells, "load_policy_once", lambda path=None: patched[0])
    monkeypatch.setattr(cells, "load_classifier_once", lambda path=None: patched[1])
    assert sweep.run(cmd3) == 0
    again = json.loads((tmp_path / "cells" / "diagonal__none__a0__n0.json").read_text())
    assert again["runs"] == 3


def test_sweep_marks_the_learned_models(patched, tmp_path):
    summary = {"models": {"classifier": {"median_all": 35.0, "median_nearest": 20.0}}}
    (tmp_path / "angles.json").write_text(json.dumps(summary))
    assert sweep.read_markers(tmp_path / "angles.json", "nearest") == {"classifier": 20.0}
    args = [*_sweep_args(tmp_path / "s"), "--methods", "none", "--angles-json"]
    assert sweep.run(sweep.parse([*args, str(tmp_path / "angles.json")])) == 0
    res = json.loads((tmp_path / "s" / "results.json").read_text())
    assert res["config"]["markers"]["classifier"] == 35.0


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--methods", "none,dng", "dng reads the scorer's posterior"),
        ("--methods", "ldmg,sum", "methods: unknown"),
        ("--angles", "0,200", "angles must lie in [0, 180]"),
        ("--noise", "0,x", "noise must be comma-separated numbers"),
        ("--runs", "0", "runs must be >= 1"),
    ],
)
def test_sweep_errors_are_one_line(capsys, flag, value, message):
    assert sweep.main([flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{sweep.PROG}: error:") and message in err and "\n" not in err


def test_angle_of_the_oracle_against_itself_is_zero(patched):
    policy, clf = patched
    res, ang = angles.measure_cell(
        policy, clf, "diagonal", "ldmg", 2, 0, SETTINGS, ["oracle", "classifier"]
    )
    per_k = ang["oracle"]
    assert len(per_k) == 10  # every DDIM level was probed
    for d in per_k.values():
        assert d["all"]["n"] > 0 and d["all"]["nan"] == 0
        assert d["all"]["q"] == [0.0] * 5 and d["nearest"]["q"] == [0.0] * 5
    # The classifier's normals are other vectors: not 0 (the measurement can fail).
    assert max(d["all"]["q"][2] for d in ang["classifier"].values()) > 1.0
    # The probe does not change the rollouts.
    plain = run_cell(
        policy, None, "diagonal", "ldmg", 2, 0, SETTINGS, False,
        scorer_factory=OracleScorerFactory(policy),
    )  # fmt: skip
    np.testing.assert_array_equal(res.outcomes, plain.outcomes)
    np.testing.assert_array_equal(res.steps, plain.steps)


def test_angles_command_pools_and_draws(patched, tmp_path):
    args = ["--out", str(tmp_path), "--layouts", "diagonal", "--methods", "none"]
    args += ["--models", "oracle,classifier", "--runs", "1", "--horizon", "4"]
    args += ["--substeps", "1", "--calls", "first", "--no-progress"]
    assert angles.run(angles.parse(args)) == 0
    summary = json.loads((tmp_path / "angles.json").read_text())["models"]
    assert summary["oracle"]["median_all"] == 0.0
    assert set(summary["classifier"]["pooled"]) == {str(k) for k in range(90, -1, -10)}
    for which in ("all", "nearest"):
        assert (tmp_path / f"angles_{which}.png").is_file()


def test_histogram_quantiles_match_numpy_to_a_bin():
    rng = np.random.default_rng(0)
    v = rng.uniform(0, 180, 5000)
    hist, n, nan = angles.histogram(np.append(v, np.nan))
    assert n == 5000 and nan == 1
    q = angles.hist_quantiles(hist)
    np.testing.assert_allclose(q, np.percentile(v, angles.QUANTILES), atol=angles.BIN_DEG)
    merged = angles.merge_hists([hist, hist])
    assert sum(e[1] for e in merged) == 10000
    assert angles.hist_quantiles(angles.histogram(np.zeros(7))[0]) == [0.0] * 5


def test_pick_best_scale_is_the_argmax():
    rates = {0.25: 0.1, 0.5: 0.3, 1.0: 0.35, 2.0: 0.6, 4.0: 0.55, 8.0: 0.2, 16.0: 0.0}
    assert scale.pick_best_scale(rates) == 2.0
    assert scale.pick_best_scale({0.5: 0.4, 2.0: 0.4, 4.0: 0.1}) == 0.5  # tie: nearest 1
    assert scale.pick_best_scale({0.25: 0.4, 4.0: 0.4, 16.0: 0.4}) == 0.25  # then smaller
    assert scale.pick_best_scale({1.0: 0.4, 8.0: 0.4}) == 1.0
    with pytest.raises(ValueError, match="at least one"):
        scale.pick_best_scale({})


def _fake_cell(stage, scorer, method, s, layout, blue, runs=10):
    counts = {"blue": blue, "red": runs - blue, "green": 0, "yellow": 0, "none": 0}
    return {
        "layout": layout,
        "method": method,
        "runs": runs,
        "target": "blue",
        "rates": {k: v / runs for k, v in counts.items()},
        "ci95": {k: [0.0, 1.0] for k in counts},
        "spec": {"stage": stage, "scorer": {"kind": scorer}, "settings": {"scale": s}},
    }


def test_scale_picks_on_a_synthetic_table():
    cmd = scale.parse(["--scorers", "classifier,oracle", "--methods", "additive,dng"])
    assert cmd.pairs() == [
        ("classifier", "additive"),
        ("classifier", "dng"),
        ("oracle", "additive"),
    ]
    val = scale.names(cmd.validation)
    blue = {0.25: 1, 0.5: 2, 1.0: 3, 2.0: 8, 4.0: 5, 8.0: 4, 16.0: 0}
    done = [
        _fake_cell("validation", sc, m, s, lay, b + (1 if m == "dng" and s == 16.0 else 0) * 9)
        for sc, m in cmd.pairs()
        for s, b in blue.items()
        for lay in val
    ]
    assert scale.picks(cmd, done) == {
        "classifier": {"additive": 2.0, "dng": 16.0},
        "oracle": {"additive": 2.0},
    }
    # One layout's cell missing: that pair is not picked yet.
    assert "oracle" not in scale.picks(cmd, done[:-1])
    keys = {c.key for c in scale.stage2_cells(cmd, scale.picks(cmd, done))}
    assert "test__classifier__dng__s16__cube_blockade" in keys
    assert not any("__s1__" in k for k in keys)  # s = 1 ran in stage 1
    s1 = {c.key for c in scale.stage1_cells(cmd)}
    assert "test__oracle__additive__s1__diagonal" in s1 and "test__none__diagonal" in s1
    assert not any("oracle__dng" in k for k in s1)  # dng: the classifier only
    table = scale.format_scale_table(cmd, done)
    assert "| classifier | Additive | 2 (80) |" in table


def test_scale_command_runs_both_stages(patched, tmp_path):
    args = ["--out", str(tmp_path), "--scorers", "oracle", "--methods", "ldmg"]
    args += ["--scales", "0.5,2", "--validation", "wall_of_three", "--test", "diagonal"]
    args += ["--runs", "1", "--horizon", "4", "--substeps", "1", "--no-progress"]
    assert scale.run(scale.parse(args)) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    best = res["config"]["best_scale"]["oracle"]["ldmg"]
    assert best in (0.5, 2.0)
    names = {p.stem for p in (tmp_path / "cells").glob("*.json")}
    assert names == {
        "val__oracle__ldmg__s0p5__wall_of_three",
        "val__oracle__ldmg__s2__wall_of_three",
        "test__oracle__ldmg__s1__diagonal",
        "test__none__diagonal",
        f"test__oracle__ldmg__s{cells.number_slug(best)}__diagonal",
    }
    assert "Each rule at its own best scale" in (tmp_path / "table.md").read_text()


def test_oracle_table_records_geometry_and_resumes(patched, tmp_path):
    args = ["--out", str(tmp_path), "--layouts", "diagonal,wall_of_three"]
    args += ["--methods", "none,additive,ldmg", "--runs", "2", "--horizon", "6"]
    args += ["--substeps", "1", "--no-progress"]
    cmd = oracle_table.parse(args)
    assert oracle_table.run(cmd) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    by = {(c["layout"], c["method"]): c for c in res["cells"]}
    assert set(by) == {(lay, m) for lay in ("diagonal", "wall_of_three") for m in cmd.method_list}
    assert by[("diagonal", "none")]["diagnostics"] is None  # no scorer, no geometry
    for lay in ("diagonal", "wall_of_three"):
        for m in ("additive", "ldmg"):
            d = by[(lay, m)]["diagnostics"]
            assert by[(lay, m)]["scorer"]["kind"] == "oracle"
            assert d["rows"] > 0 and len(d["cos_f_n_nearest_q"]) == 5
            assert -1.0 <= d["cos_f_n_nearest_q"][2] <= 1.0
            assert 0.0 <= d["toward_nearest_share"] <= 1.0
    table = (tmp_path / "table.md").read_text()
    assert "**wall_of_three**" in table and "(target)" in table and "(avoid)" in table
    assert table.count("| LDMG |") == 2
    stamp = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")}
    assert len(stamp) == 6
    assert oracle_table.run(cmd) == 0  # finished cells are kept, not rerun
    assert stamp == {p.name: p.stat().st_mtime_ns for p in (tmp_path / "cells").glob("*.json")}


def test_oracle_table_refuses_dng(capsys):
    assert oracle_table.main(["--methods", "dng"]) == 2
    assert "posterior" in capsys.readouterr().err


def test_study_cells_record_the_hashes_of_the_checkpoints_they_ran(tiny, tmp_path):
    """A spec names its checkpoints by path (None: the shipped ones, which change over
    time); the cell records the sha256 of the weights that made it."""
    from ldmg.models.io import file_sha256, save_checkpoint

    policy, clf = tiny
    save_checkpoint(tmp_path / "p", policy, policy.config)
    save_checkpoint(tmp_path / "c", clf, clf.config)
    spec = {
        "layout": "diagonal",
        "method": "additive",
        "runs": 2,
        "seed": 0,
        "settings": {"substeps": 1, "horizon": 4},
        "policy": str(tmp_path / "p"),
        "classifier": str(tmp_path / "c"),
    }
    out = cells.run_study_cell(spec)
    assert out["checkpoints"] == {
        "policy": file_sha256(tmp_path / "p" / "model.safetensors"),
        "classifier": file_sha256(tmp_path / "c" / "model.safetensors"),
    }
