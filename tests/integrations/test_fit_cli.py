"""``ldmg fit`` and ``ldmg cubes export-lerobot`` in the main environment (no lerobot): the
commands are in the tree and importable, and the input checks that need no lerobot give one
line and exit status 2 with nothing written. The fits themselves run in the LeRobot
environment (tests/integrations/test_lerobot.py)."""

from __future__ import annotations

import json

import pytest

from ldmg.cli import TREE, main


def _fake_dataset(path):
    (path / "meta").mkdir(parents=True)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [2]},
        "observation.environment_state": {"dtype": "float32", "shape": [8]},
        "action": {"dtype": "float32", "shape": [2]},
    }
    (path / "meta" / "info.json").write_text(
        json.dumps({"codebase_version": "v3.0", "fps": 10, "features": feats})
    )
    return path


def test_fit_group_is_in_the_tree():
    assert set(TREE["fit"][1]) == {"classifier", "dynamics"}
    assert "export-lerobot" in TREE["cubes"][1] and "train-lerobot" not in TREE["cubes"][1]
    assert "lerobot-table" in TREE["study"][1]


@pytest.mark.parametrize("what", ["classifier", "dynamics"])
def test_fit_input_errors_are_one_line(what, tmp_path, capsys):
    data = _fake_dataset(tmp_path / "ds")
    (tmp_path / "plain").mkdir()
    out = tmp_path / "out"
    cases = [
        (tmp_path / "missing", ["--label-key", "outcome"], "no such directory"),
        (tmp_path / "plain", ["--label-key", "outcome"], "not a LeRobotDataset"),
        (data, ["--label-key", "outcome"], "'outcome'"),
        (data, ["--label-key", "action", "--obs-keys", "observation.images.top"], "--obs-keys"),
    ]
    for dataset, extra, word in cases:
        argv = ["fit", what, "--dataset", str(dataset), "--out", str(out), *extra]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"ldmg fit {what}: error: ") and err.count("\n") == 1, err
        assert word in err, err
        assert not out.exists()


def test_export_lerobot_errors_are_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["cubes", "export-lerobot", "--data", str(tmp_path / "nope.zarr"), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("lerobot" in err or "no such store" in err), err
    assert not out.exists()


def test_eval_scorer_must_be_a_name_or_a_fitted_dir(tmp_path, capsys):
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--out", str(tmp_path / "o")]
    assert main([*argv, "--scorer", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ldmg fit" in err, err
