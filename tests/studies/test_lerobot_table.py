"""``ldmg study lerobot-table`` (was results/lerobot/make_table.py): rebuilt from the cells
kept in results/lerobot/results.json, it gives results/lerobot/table.md's tables again, with
the method names of ldmg.harness.results."""

from __future__ import annotations

import json
from pathlib import Path

from ldmg.cli import main
from ldmg.harness.results import METHOD_LABELS

ROOT = Path(__file__).resolve().parents[2]
KEPT = ROOT / "results" / "lerobot"


def _eval_dir(path: Path, part: dict) -> Path:
    """An ``ldmg cubes eval`` output holding the kept cells of one part."""
    cfg = part["configs"][0]
    config = {
        **{k: cfg[k] for k in ("settings", "runs", "seed", "environment")},
        "checkpoints": {
            "policy": cfg["policy"],
            "classifier": {"sha256": cfg["classifier_sha256"]},
        },
    }
    path.mkdir(parents=True)
    (path / "results.json").write_text(json.dumps({"config": config, "cells": part["cells"]}))
    return path


def test_lerobot_table_rebuilds_the_kept_table(tmp_path):
    kept = json.loads((KEPT / "results.json").read_text())
    lr50 = _eval_dir(tmp_path / "lr50", kept["lerobot_50"])
    lr200 = _eval_dir(tmp_path / "lr200", kept["lerobot_200"])
    sh50 = _eval_dir(tmp_path / "sh50", kept["shipped_50"]) / "results.json"
    sh200 = _eval_dir(tmp_path / "sh200", kept["shipped_200"]) / "results.json"
    out = tmp_path / "out"
    argv = ["study", "lerobot-table", "--lerobot", str(lr50), "--lerobot200", str(lr200)]
    argv += ["--shipped50", str(sh50), "--shipped200", str(sh200), "--out", str(out)]
    assert main([*argv, "--header", str(KEPT / "header.md")]) == 0
    got = (out / "table.md").read_text()
    want = (KEPT / "table.md").read_text()
    # make_table.py re-declared two names; the command uses the harness's
    for old, new in (
        ("| Positive |", "| Positive only |"),
        ("| LDMG-inflow |", "| LDMG (inflow only) |"),
    ):
        want = want.replace(old, new)
    assert got.strip() == want.strip()
    assert METHOD_LABELS["ldmg_inflow"] in got
    data = json.loads((out / "results.json").read_text())
    assert sorted(data) == sorted(kept)
    assert len(data["lerobot_200"]["cells"]) == len(kept["lerobot_200"]["cells"])


def test_lerobot_table_missing_file_is_one_line(tmp_path, capsys):
    argv = ["study", "lerobot-table", "--lerobot", str(tmp_path / "nope")]
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such results file" in err
    assert not (tmp_path / "o").exists()


def test_results_hold_data_only():
    import subprocess

    files = subprocess.run(
        ["git", "ls-files", "results"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert files and not [f for f in files if f.endswith((".py", ".sh"))]
