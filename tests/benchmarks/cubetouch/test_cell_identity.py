"""A cell's identity decides whether a cell file on disk is reused: the layout's content,
the checkpoints' sha256, the settings; local evaluation keeps every finished cell."""

from __future__ import annotations

import json

import pytest
import torch

from ldmg.benchmarks.cubetouch.evaluation import cell as cell_mod
from ldmg.benchmarks.cubetouch.evaluation import evaluate as cli_eval
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.policy import DiffusionPolicy, PolicyConfig


@pytest.fixture()
def tiny(monkeypatch):
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, n_layers=1)).eval()
    policy.checkpoint = {"path": "tiny", "sha256": "0" * 64}
    clf.checkpoint = {"path": "tiny", "sha256": "1" * 64}
    info = {"policy": policy.checkpoint, "classifier": clf.checkpoint}
    monkeypatch.setattr(cli_eval, "load_models", lambda p, c: (policy, clf, info))
    ran: list[str] = []
    real = cell_mod.run_cell

    def counting(*a, **kw):
        res = real(*a, **kw)
        ran.append(f"{res.layout}/{res.method}")
        return res

    monkeypatch.setattr(cell_mod, "run_cell", counting)
    return policy, ran


def _eval(out, layouts, *extra):
    argv = ["--methods", "none,ldmg", "--runs", "2", "--horizon", "5", "--substeps", "1"]
    for lay in layouts:
        argv += ["--layout", str(lay)]
    return cli_eval.main([*argv, "--out", str(out), "--no-progress", *extra])


def test_local_eval_keeps_each_cell_and_reruns_only_stale_ones(tiny, tmp_path, capsys):
    policy, ran = tiny
    spec = get_layout("diagonal").to_dict()
    lay = tmp_path / "mine.json"
    lay.write_text(json.dumps({**spec, "name": "mine"}))
    out = tmp_path / "out"
    assert _eval(out, ["cube_blockade", lay]) == 0
    assert sorted(ran) == ["cube_blockade/ldmg", "cube_blockade/none", "mine/ldmg", "mine/none"]
    first = json.loads((out / "results.json").read_text())
    assert sorted(p.name for p in (out / "cells").glob("*.json")) == [
        "cube_blockade__ldmg.json",
        "cube_blockade__none.json",
        "mine__ldmg.json",
        "mine__none.json",
    ]
    # A rerun reuses every finished cell: nothing runs, the same results.
    ran.clear()
    assert _eval(out, ["cube_blockade", lay]) == 0
    assert ran == []
    again = json.loads((out / "results.json").read_text())
    assert [c["counts"] for c in again["cells"]] == [c["counts"] for c in first["cells"]]
    # Editing the layout file in place (same name, same path) makes its cells stale.
    moved = {**spec, "name": "mine", "agent": {**spec["agent"], "jitter": 0}}
    lay.write_text(json.dumps(moved))
    capsys.readouterr()
    ran.clear()
    assert _eval(out, ["cube_blockade", lay]) == 0
    assert sorted(ran) == ["mine/ldmg", "mine/none"]
    err = capsys.readouterr().err
    assert "mine__none: the file on disk is stale (its layout_sha256 differ)" in err
    # Another policy (another sha256) makes every cell stale; other settings too.
    ran.clear()
    policy.checkpoint["sha256"] = "2" * 64  # what load_models reports
    assert _eval(out, ["cube_blockade", lay]) == 0
    assert len(ran) == 4
    ran.clear()
    assert _eval(out, ["cube_blockade", lay], "--scale", "0.5") == 0
    assert sorted(ran) == ["cube_blockade/ldmg", "cube_blockade/none", "mine/ldmg", "mine/none"]
    # The results name checkpoints by sha256; no machine path of the cells' checkpoints.
    res = json.loads((out / "results.json").read_text())
    cell = res["cells"][0]
    assert cell["identity"]["checkpoints"] == {"policy": "2" * 64, "classifier": "1" * 64}
    assert str(tmp_path) not in json.dumps(res["cells"])


def test_a_cell_file_without_identity_or_damaged_is_rerun(tiny, tmp_path):
    _, ran = tiny
    out = tmp_path / "out"
    assert _eval(out, ["diagonal"]) == 0 and len(ran) == 2
    (out / "cells" / "diagonal__none.json").write_text('{"layout": "diagonal", "runs": 2')
    d = json.loads((out / "cells" / "diagonal__ldmg.json").read_text())
    d.pop("identity")
    (out / "cells" / "diagonal__ldmg.json").write_text(json.dumps(d))
    ran.clear()
    assert _eval(out, ["diagonal"]) == 0
    assert sorted(ran) == ["diagonal/ldmg", "diagonal/none"]


def test_shipped_checkpoints_are_named_by_package_path(tmp_path):
    from ldmg.models.io import checkpoint_name, default_policy_path, load_policy

    assert load_policy().checkpoint["path"] == "ldmg/assets/checkpoints/policy"
    assert checkpoint_name(default_policy_path()) == "ldmg/assets/checkpoints/policy"
    assert checkpoint_name(tmp_path / "run7" / "policy") == "policy"
    assert checkpoint_name("runs/p") == "runs/p"
