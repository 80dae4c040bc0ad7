"""The evaluation harness on tiny untrained models: shapes, counts, seeding, CLI output."""

import json

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, episode_seed, run_cell
from ldmg.harness.stats import wilson_interval
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.policy import DiffusionPolicy, PolicyConfig


@pytest.fixture(scope="module")
def tiny_models():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, n_layers=1)).eval()
    return policy, clf


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(46, 50)
    assert abs(lo - 0.8112) < 1e-3 and abs(hi - 0.9685) < 1e-3
    assert wilson_interval(0, 50)[0] == 0.0 and wilson_interval(50, 50)[1] == 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_settings_validation_names_the_field():
    with pytest.raises(ValueError, match="horizon"):
        EvalSettings(horizon=0)
    with pytest.raises(ValueError, match="rho"):
        EvalSettings(rho=-1)
    with pytest.raises(ValueError, match="method"):
        EvalSettings().guidance("sum")
    g = EvalSettings().guidance("none")
    assert g.scale == 0.0 and g.repeats == 4  # DynaGuide's control: s = 0, same M repeats


@pytest.mark.parametrize("method", ["none", "ldmg"])
def test_cell_counts_sum_and_seed_reproduces(tiny_models, method):
    policy, clf = tiny_models
    s = EvalSettings(horizon=12, substeps=1)
    a = run_cell(
        policy,
        clf,
        "cube_blockade",
        method,
        4,
        seed=3,
        settings=s,
        progress=False,
        record_trajectories=True,
        collect_diagnostics=True,
    )
    b = run_cell(policy, clf, "cube_blockade", method, 4, seed=3, settings=s, progress=False)
    d = a.to_dict()
    assert sum(d["counts"].values()) == 4
    assert abs(sum(d["rates"].values()) - 1) < 1e-9
    assert np.array_equal(a.outcomes, b.outcomes) and np.array_equal(a.steps, b.steps)
    assert all(len(t) == st + 1 for t, st in zip(a.trajectories, a.steps, strict=True))
    assert (a.steps <= 12).all()
    if method == "ldmg":
        assert a.diagnostics["cos_f_n"].shape[1] == 3
    else:
        assert a.diagnostics is None


def test_methods_share_start_states(tiny_models):
    policy, clf = tiny_models
    s = EvalSettings(horizon=1, substeps=1)
    a = run_cell(
        policy,
        clf,
        "diagonal",
        "none",
        3,
        seed=1,
        settings=s,
        progress=False,
        record_trajectories=True,
    )
    b = run_cell(
        policy,
        clf,
        "diagonal",
        "additive",
        3,
        seed=1,
        settings=s,
        progress=False,
        record_trajectories=True,
    )
    for ta, tb in zip(a.trajectories, b.trajectories, strict=True):
        assert np.array_equal(ta[0], tb[0])
    assert episode_seed(0, 1) != episode_seed(1, 0)


def test_one_at_a_time_mode_runs_same_episodes(tiny_models):
    policy, clf = tiny_models
    s1 = EvalSettings(horizon=3, substeps=1, batch=1)
    r = run_cell(
        policy,
        clf,
        "cube_blockade",
        "positive",
        2,
        seed=0,
        settings=s1,
        progress=False,
        record_trajectories=True,
    )
    assert r.runs == 2 and len(r.trajectories) == 2


def test_eval_cli_writes_results_and_table(tiny_models, tmp_path, monkeypatch):
    from ldmg import cli
    from ldmg.benchmarks.cubetouch.evaluation import evaluate as cli_eval

    policy, clf = tiny_models
    policy.checkpoint = {"path": "tiny", "sha256": "0" * 64}
    clf.checkpoint = {"path": "tiny", "sha256": "1" * 64}
    monkeypatch.setattr(
        cli_eval, "load_models", lambda p, c: (policy, clf, {"policy": policy.checkpoint})
    )
    rc = cli.main(
        [
            "cubes",
            "eval",
            "--layout",
            "cube_blockade",
            "--layout",
            "diagonal",
            "--methods",
            "none,ldmg",
            "--runs",
            "2",
            "--seed",
            "0",
            "--horizon",
            "5",
            "--substeps",
            "1",
            "--out",
            str(tmp_path),
            "--no-progress",
        ]
    )
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert len(res["cells"]) == 4
    cell = res["cells"][0]
    assert set(cell["counts"]) == {"blue", "red", "green", "yellow", "none"}
    assert sum(cell["counts"].values()) == 2
    assert res["config"]["settings"]["substeps"] == 1
    table = (tmp_path / "table.md").read_text()
    assert "cube_blockade / diagonal" in table and "LDMG" in table and " / " in table


def test_ablation_cells_are_unique_and_skip_redundant_controls(tmp_path):
    from ldmg.benchmarks.cubetouch.evaluation.reproduce import (
        _ablation_cells,
        _cell_key,
        ablation_configs,
    )
    from ldmg.harness.cells import Cell, cell_path

    cells = _ablation_cells(200)
    names = [c[0] for c in ablation_configs(200)]
    assert names[0] == "default" and len(set(names)) == len(names)
    keys = [_cell_key(n, lay, m) for n, _, _, lay, m in cells]
    assert len(set(keys)) == len(cells)
    for k in keys:  # valid keys, and the file names the committed cell files use
        assert cell_path(tmp_path, Cell(k).key).parent == tmp_path / "cells"
    assert "classifier-softmax_ce__cube_blockade__additive" in keys
    # "none" does not depend on s, the negatives or the classifier: run once per repeat mode.
    nones = {n for n, _, _, _, m in cells if m == "none"}
    assert nones == {"default", "repeat=renoise"}


def test_comparison_text_states_the_measured_order():
    from ldmg.benchmarks.cubetouch.evaluation.reproduce import comparison_text

    def cell(layout, method, blue):
        lo, hi = wilson_interval(blue, 50)
        return {
            "layout": layout,
            "method": method,
            "rates": {"blue": blue / 50},
            "ci95": {"blue": [lo, hi]},
        }

    cells = [
        cell(lay, m, b)
        for lay in ("cube_blockade", "diagonal")
        for m, b in [("none", 5), ("additive", 45), ("perp_neg", 20), ("ldmg", 10)]
    ]
    text = comparison_text(cells)
    assert "below Additive with non-overlapping intervals" in text
    assert "Additive > Perp-Neg > LDMG" in text


def test_pct_rounds_halves_up_whatever_the_float_error() -> None:
    from ldmg.harness.stats import pct

    # 69/200 = 0.345 is 34.4999... in float, 109/200 = 0.545 is 54.5000...1: both halves
    assert [pct(c / 200) for c in (69, 109, 1, 0, 200)] == ["35", "55", "1", "0", "100"]
    assert pct(0.344) == "34" and pct(2 / 3) == "67"


def _patch_models(monkeypatch, tiny_models):
    from ldmg.benchmarks.cubetouch.evaluation import evaluate as cli_eval

    policy, clf = tiny_models
    policy.checkpoint = {"path": "tiny", "sha256": "0" * 64}
    clf.checkpoint = {"path": "tiny", "sha256": "1" * 64}
    monkeypatch.setattr(
        cli_eval, "load_models", lambda p, c: (policy, clf, {"policy": policy.checkpoint})
    )


def test_eval_cli_on_a_json_layout_with_its_own_target_and_avoid_list(
    tiny_models, tmp_path, monkeypatch
):
    from ldmg import cli

    _patch_models(monkeypatch, tiny_models)
    spec = {
        "name": "green_goal",
        "agent": {"xy": [256, 256], "jitter": 10},
        "cubes": {
            "blue": {"xy": [80, 80], "jitter": 0},
            "red": {"xy": [430, 80], "jitter": 0},
            "green": {"xy": [80, 430], "jitter": 0},
            "yellow": {"xy": [430, 430], "jitter": 0},
        },
        "target": "green",
        "avoid": ["red"],
    }
    path = tmp_path / "green_goal.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out"
    argv = ["cubes", "eval", "--layout", str(path), "--methods", "none,ldmg", "--runs", "2"]
    argv += ["--horizon", "4", "--substeps", "1", "--out", str(out), "--no-progress"]
    assert cli.main(argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert [c["layout"] for c in res["cells"]] == ["green_goal", "green_goal"]
    for cell in res["cells"]:
        assert cell["target"] == "green" and cell["avoid"] == ["red"]
        assert sum(cell["counts"].values()) == 2
        assert set(cell["rates_touching"]) == {"blue", "red", "green", "yellow"}
    assert res["config"]["layouts"][0]["target"] == "green"
    assert "Green% ↑" in (out / "table.md").read_text()


@pytest.mark.parametrize(
    "flags, needle",
    [
        (["--scale", "-1"], "scale"),
        (["--rho", "0"], "rho"),
        (["--runs", "0"], "runs"),
        (["--methods", "ldmg,nope"], "methods"),
        (["--runs", "x"], "--runs"),
        (["--backend", "nope"], "--backend"),
        (["--bogus"], "--bogus"),
        (["--temperature", "0"], "temperature"),
        (["--sigma", "0"], "sigma"),
        (["--layout", "no_such_layout"], "layout"),
    ],
)
def test_eval_cli_errors_are_one_line_with_status_2(
    tiny_models, tmp_path, monkeypatch, capsys, flags, needle
):
    from ldmg import cli

    _patch_models(monkeypatch, tiny_models)
    argv = ["cubes", "eval", "--out", str(tmp_path), "--no-progress"]
    if "--layout" not in flags:
        argv += ["--layout", "cube_blockade"]
    assert cli.main(argv + flags) == 2
    err = capsys.readouterr().err.strip()
    assert (
        len(err.splitlines()) == 1 and err.startswith("ldmg cubes eval: error:") and needle in err
    )


def test_damaged_checkpoint_is_named_in_one_line(tmp_path, capsys):
    import shutil

    from ldmg import cli
    from ldmg.models.io import default_classifier_path, load_classifier

    ckpt = tmp_path / "clf"
    shutil.copytree(default_classifier_path(), ckpt)
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])  # truncated
    with pytest.raises(ValueError, match=r"damaged.*model\.safetensors"):
        load_classifier(ckpt)
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--classifier", str(ckpt), "--runs", "1"]
    assert cli.main([*argv, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(weights) in err


def test_eval_cli_protocol_backend_and_oracle_scorer(tiny_models, tmp_path, monkeypatch):
    from ldmg import cli

    _patch_models(monkeypatch, tiny_models)
    base = [
        "cubes",
        "eval",
        "--layout",
        "cube_blockade",
        "--runs",
        "2",
        "--horizon",
        "4",
        "--no-progress",
    ]
    base += ["--substeps", "1"]
    out = tmp_path / "dg"
    argv = [*base, "--methods", "none,additive", "--protocol", "dynaguide", "--backend", "pymunk"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    st = res["config"]["settings"]
    assert res["config"]["protocol"]["name"] == "dynaguide"
    assert (st["scale"], st["negatives"], st["contact"], st["layout_redraw"]) == (
        0.5,
        "mean",
        "control_step",
        False,
    )
    assert st["backend"] == "pymunk"
    # A single flag overrides the protocol's choice.
    out = tmp_path / "dg_s1"
    assert cli.main([*argv, "--scale", "1", "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text())["config"]["settings"]["scale"] == 1.0
    out = tmp_path / "oracle"
    argv = [*base, "--methods", "ldmg", "--scorer", "oracle", "--temperature", "20"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["scorer"]["kind"] == "oracle"
    assert sum(res["cells"][0]["counts"].values()) == 2


def test_eval_config_file_gives_the_config_of_the_equivalent_flags(
    tiny_models, tmp_path, monkeypatch
):
    from ldmg import cli

    _patch_models(monkeypatch, tiny_models)
    flags = ["--layout", "cube_blockade", "--layout", "diagonal", "--methods", "none,ldmg"]
    flags += ["--runs", "2", "--seed", "3", "--horizon", "4", "--substeps", "1", "--rho", "0.3"]
    flags += ["--protocol", "dynaguide", "--scale", "1.5", "--no-progress"]
    assert cli.main(["cubes", "eval", *flags, "--out", str(tmp_path / "a")]) == 0
    a = json.loads((tmp_path / "a" / "results.json").read_text())["config"]
    # The file holds the options the flags gave (only those), nested like the dataclasses.
    spec = {
        "layout": ["cube_blockade", "diagonal"],
        "methods": "none,ldmg",
        "runs": 2,
        "seed": 3,
        "protocol": "dynaguide",
        "settings": {"horizon": 4, "substeps": 1, "rho": 0.3, "scale": 1.5},
        "progress": False,
        "out": str(tmp_path / "b"),
    }
    (tmp_path / "c.json").write_text(json.dumps(spec))
    assert cli.main(["cubes", "eval", "--config", str(tmp_path / "c.json")]) == 0
    b = json.loads((tmp_path / "b" / "results.json").read_text())["config"]
    # results.json's config["cli"] is itself a --config file that gives the same run.
    (tmp_path / "cli.json").write_text(json.dumps({**a["cli"], "out": str(tmp_path / "c")}))
    assert cli.main(["cubes", "eval", "--config", str(tmp_path / "cli.json")]) == 0
    c = json.loads((tmp_path / "c" / "results.json").read_text())["config"]
    for other in (b, c):
        assert other["cli"] == {**a["cli"], "out": other["cli"]["out"]}
        drop = ("environment", "cli")
        assert {k: v for k, v in other.items() if k not in drop} == {
            k: v for k, v in a.items() if k not in drop
        }
    assert a["settings"]["scale"] == 1.5 and a["settings"]["negatives"] == "mean"
    # A flag overrides the file; a bad value in the file is one line too.
    assert cli.main(["cubes", "eval", "--config", str(tmp_path / "c.json"), "--runs", "1"]) == 0
    assert json.loads((tmp_path / "b" / "results.json").read_text())["config"]["runs"] == 1


@pytest.mark.parametrize(
    "spec, needle",
    [
        ({"settings": {"rho": 0}}, "rho"),
        ({"settings": {"nope": 1}}, "nope"),
        ({"runs": 0}, "runs"),
    ],
)
def test_eval_bad_config_file_is_one_line(tmp_path, capsys, spec, needle):
    from ldmg import cli

    (tmp_path / "c.json").write_text(json.dumps({"layout": ["cube_blockade"], **spec}))
    argv = ["cubes", "eval", "--config", str(tmp_path / "c.json"), "--out", str(tmp_path / "o")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert (
        len(err.splitlines()) == 1 and err.startswith("ldmg cubes eval: error:") and needle in err
    )


def test_eval_help(capsys):
    from ldmg import cli

    with pytest.raises(SystemExit) as exit_:
        cli.main(["cubes", "eval", "--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--layout", "--n-action-steps", "--no-progress", "--oracle-clip", "--config"):
        assert flag in out


def test_lerobot_policy_without_lerobot_is_one_line(tmp_path, capsys):
    """``--policy lerobot:DIR`` where lerobot is not installed (this environment): one line,
    status 2, nothing written; lerobot is imported only for such a spec."""
    import importlib.util
    import sys

    from ldmg import cli

    if importlib.util.find_spec("lerobot") is not None:
        pytest.skip("lerobot is installed here (tests/test_lerobot.py covers the spec)")
    out = tmp_path / "o"
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--policy", f"lerobot:{tmp_path}"]
    assert cli.main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ldmg cubes eval: error: --policy lerobot:"), err
    assert "lerobot is not installed" in err and "ldmg[lerobot]" in err, err
    assert not out.exists() and "lerobot" not in sys.modules


@pytest.mark.slow
def test_reproduce_reports_the_unguided_row_under_plain_ddim_too(tmp_path, monkeypatch):
    """``ldmg cubes reproduce`` runs the unguided policy a second time with M = 1 (plain DDIM),
    writes those cells to unguided_plain_ddim.json, and puts both rows in table1.md; the
    plain-DDIM cells are the ones ``run_cell`` gives with substeps = 1."""
    from ldmg import cli
    from ldmg.benchmarks.cubetouch.evaluation import reproduce as cli_reproduce
    from ldmg.models.io import (
        default_classifier_path,
        default_policy_path,
        load_classifier,
        load_policy,
    )

    short = {"horizon": 12}
    real = cli_reproduce.EvalSettings
    monkeypatch.setattr(cli_reproduce, "EvalSettings", lambda **kw: real(**{**short, **kw}))
    argv = ["cubes", "reproduce", "--runs", "3", "--seed", "5", "--no-figures", "--no-progress"]
    assert cli.main([*argv, "--threads", "1", "--out", str(tmp_path)]) == 0
    ddim = json.loads((tmp_path / "unguided_plain_ddim.json").read_text())
    assert [c["layout"] for c in ddim["cells"]] == ["cube_blockade", "diagonal"]
    assert {c["method"] for c in ddim["cells"]} == {"none"}
    assert ddim["config"]["settings"]["substeps"] == 1
    main = json.loads((tmp_path / "results.json").read_text())
    assert len(main["cells"]) == 8 and main["config"]["settings"]["substeps"] == 4
    table = (tmp_path / "table1.md").read_text()
    assert cli_reproduce.PLAIN_DDIM_LABEL in table
    policy, clf = load_policy(default_policy_path()), load_classifier(default_classifier_path())
    direct = run_cell(policy, clf, "diagonal", "none", 3, 5, real(horizon=12, substeps=1))
    assert ddim["cells"][1]["counts"] == direct.to_dict()["counts"]
    assert ddim["cells"][1]["mean_steps"] == direct.to_dict()["mean_steps"]
    # --no-plain-ddim-row leaves it out.
    out2 = tmp_path / "no_row"
    assert cli.main([*argv, "--threads", "1", "--no-plain-ddim-row", "--out", str(out2)]) == 0
    assert not (out2 / "unguided_plain_ddim.json").exists()
    assert cli_reproduce.PLAIN_DDIM_LABEL not in (out2 / "table1.md").read_text()
