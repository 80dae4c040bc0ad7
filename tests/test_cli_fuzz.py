"""Bad input to every command of ``ldmg.cli.TREE``: exit status 2, one line on stderr naming
the flag or file, no traceback, nothing written.

The cases are generated from each command's typed config (its fields: --config, --out,
seeds, numbers) plus a table of the cases issue 27 lists; each runs in-process in an empty
working directory whose tree is compared before and after.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import typing
from pathlib import Path

import pytest

from ldmg import cli
from ldmg.harness.cli import _dataclasses_of

# The first word of the commands that take a sub-command.
SUBCOMMANDS = {
    "ldmg cubes train": "policy",
    "ldmg cubes train-latent": "encoder",
    "ldmg cubes report": "policy",
    "ldmg calvin train": "policy",
}


# The required options of the commands that have some (so that the bad one is reached).
REQUIRED = {
    "ldmg cubes eval": ["--layout", "diagonal", "--out", "o"],
    "ldmg cubes conditions": ["--layout", "diagonal"],
    "ldmg cubes heldout": ["--dynamics", "d", "--latent-cache", "c"],
    "ldmg cubes export-lerobot": ["--data", "d.zarr", "--out", "o"],
    "ldmg study lerobot-table": ["--lerobot", "l"],
    "ldmg study lerobot-diagnose": ["--policy", "p"],
    "ldmg fit classifier": ["--dataset", "d", "--label-key", "outcome", "--out", "o"],
    "ldmg fit dynamics": ["--dataset", "d", "--out", "o"],
}


def _fields(name: str, module: str) -> dict[str, typing.Any]:
    """A command's config fields (nested ones flattened) -> their types."""
    mod = importlib.import_module(module)
    sub = SUBCOMMANDS.get(name)
    roots: list[typing.Any] = []
    for attr in ("COMMANDS", "REPORTS"):
        table = getattr(mod, attr, None)
        if isinstance(table, dict) and sub in table:
            v = table[sub]
            roots.append(v[0] if isinstance(v, tuple) else v)
    if not roots:
        try:
            roots.append(typing.get_type_hints(mod.parse)["return"])
        except Exception:
            return {}
    out: dict[str, typing.Any] = {}
    for root in roots:
        for dc in _dataclasses_of(root):
            hints = typing.get_type_hints(dc, include_extras=True)
            for f in dataclasses.fields(dc):
                out.setdefault(f.name, hints[f.name])
    return out


def _cases() -> list[tuple[str, list[str], str]]:
    """(id, argv, a word the error line must contain)."""
    cases = []
    for name, module in cli.commands():
        words = name.split()[1:]
        if name in SUBCOMMANDS:
            words.append(SUBCOMMANDS[name])
        words += REQUIRED.get(name, [])
        fields = _fields(name, module)
        cases.append((f"{name} unknown-flag", [*words, "--no-such-flag", "1"], "--no-such-flag"))
        if "config" in fields:
            cases += [
                (f"{name} config-missing", [*words, "--config", "missing.json"], "missing.json"),
                (f"{name} config-list", [*words, "--config", "list.json"], "list.json"),
                (f"{name} config-deep", [*words, "--config", "deep.json"], "deep.json"),
                (f"{name} config-unknown", [*words, "--config", "unknown.json"], "bogus"),
            ]
            if "seed" in fields:
                cases.append((f"{name} config-seed", [*words, "--config", "seed.json"], "seed"))
            if "out" in fields:
                cases.append((f"{name} config-out", [*words, "--config", "out.json"], "out"))
            if "progress" in fields:
                cases.append(
                    (f"{name} config-progress", [*words, "--config", "progress.json"], "progress")
                )
        if "out" in fields and "Path" in str(fields["out"]):
            cases += [
                (f"{name} out-empty", [*words, "--out", ""], "--out"),
                (f"{name} out-under-file", [*words, "--out", "file.txt/sub"], "--out"),
            ]
        if fields.get("seed") is int:
            cases.append((f"{name} seed-negative", [*words, "--seed", "-5"], "--seed"))
        for k in ("runs", "episodes", "workers", "steps", "n"):
            if fields.get(k) is int:
                cases.append((f"{name} {k}-text", [*words, f"--{k}", "abc"], f"--{k}"))
    return cases


# The cases issue 27 names (and their neighbours), each with a word its line must hold.
TABLE = [
    (["cubes", "eval", "--out", "o"], "--layout"),
    (["cubes", "eval", "--layout", "diagonal", "--out", ""], "--out"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "file.txt"], "--out"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--methods", "none,none"], "twice"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--scale", "inf"], "--scale"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--scale", "nan"], "--scale"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--seed", "-5"], "--seed"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--substeps", "0"], "--substeps"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--address", "1.2.3.4:5"], "ray"),
    (["cubes", "eval", "--layout", "deep.json", "--out", "o"], "deep.json"),
    (["cubes", "eval", "--layout", "list.json", "--out", "o"], "list.json"),
    (["cubes", "eval", "--layout", "evil.json", "--out", "o"], "name"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--policy", "file.txt"], "file.txt"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--policy", "ckpt_list"], "ckpt_list"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--policy", "ckpt_bad"], "down"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--config", "runs_true.json"], "runs"),
    (["cubes", "reproduce", "--shard", "0/2", "--out", "o"], "--ablation"),
    (["cubes", "reproduce", "--assemble-only", "--out", "o"], "--ablation"),
    (["cubes", "reproduce", "--out", "file.txt"], "--out"),
    (["cubes", "reproduce", "--config", "runs_true.json"], "runs"),
    (["cubes", "show", "--draws", "1000000000", "--out", "x.png"], "--draws"),
    (["cubes", "show", "--config", "workers.json"], "workers"),
    (["cubes", "collect", "--workers", "0"], "--workers"),
    (["cubes", "collect", "--workers", "-1"], "--workers"),
    (["cubes", "collect", "--episodes", "1000000000000"], "--episodes"),
    (["cubes", "collect", "--episodes", "6"], "--episodes"),
    (["cubes", "collect", "--out", "file.txt", "--overwrite"], "--out"),
    (["cubes", "collect", "--out", "mine", "--overwrite"], "mine"),
    (["cubes", "collect", "--config", "progress.json"], "progress"),
    (["cubes", "collect", "--config", "workers.json"], "workers"),
    (["cubes", "train", "policy", "--n-groups", "0"], "n-groups"),
    (["cubes", "train", "policy", "--obs-dim", "3"], "--obs-dim"),
    (["cubes", "train", "classifier", "--n-classes", "3"], "--n-classes"),
    (["cubes", "conditions", "--layout", "evil.json"], "name"),
    (["cubes", "conditions", "--layout", "diagonal", "--out", "file.txt/x.json"], "--out"),
    (["cubes", "collect", "--out", "m.zarr", "--episodes", "4"], "manifest"),
    (["calvin", "collect", "--out", "m.zarr", "--episodes", "1"], "manifest"),
    (["calvin", "collect", "--workers", "0"], "--workers"),
    (["calvin", "collect", "--out", "file.txt", "--overwrite"], "--out"),
    (["calvin", "collect", "--out", "mine", "--overwrite"], "mine"),
    (["calvin", "sets", "--out", "mine"], "--out"),
    (
        [
            "calvin",
            "eval",
            "--policy",
            "ckpt_list",
            "--dynamics",
            "ckpt_list",
            "--sets",
            "list.json",
        ],
        "ckpt_list",
    ),
    (["calvin", "eval", "--runs", "0"], "--runs"),
    (["cubes", "eval", "--layout", "diagonal", "--out", "o", "--executor", "bogus"], "bogus"),
]


@pytest.fixture()
def bad_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "list.json").write_text("[1, 2]")
    (tmp_path / "deep.json").write_text("[" * 100_000 + "]" * 100_000)
    (tmp_path / "unknown.json").write_text('{"bogus": 1}')
    (tmp_path / "seed.json").write_text('{"seed": "abc"}')
    (tmp_path / "out.json").write_text('{"out": 5}')
    (tmp_path / "progress.json").write_text('{"progress": "no"}')
    (tmp_path / "runs_true.json").write_text('{"runs": true}')
    (tmp_path / "workers.json").write_text('{"workers": "x"}')
    layout = {"name": "../../etc/evil", "agent": {"xy": [250, 250]}, "cubes": {}}
    (tmp_path / "evil.json").write_text(json.dumps(layout))
    (tmp_path / "m.zarr.shards").mkdir()
    (tmp_path / "m.zarr.shards" / "manifest.json").write_text("[1]")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep")
    (tmp_path / "ckpt_list").mkdir()
    (tmp_path / "ckpt_list" / "config.json").write_text("[1]")
    # A policy checkpoint whose config does not match its weights.
    from ldmg.models.io import save_checkpoint
    from ldmg.models.policy import DiffusionPolicy, PolicyConfig

    save_checkpoint(
        tmp_path / "ckpt_bad", DiffusionPolicy(PolicyConfig(down_dims=(8, 16), n_groups=4)),
        PolicyConfig(down_dims=(8, 16), n_groups=4),
    )  # fmt: skip
    cfg = json.loads((tmp_path / "ckpt_bad" / "config.json").read_text())
    cfg["config"]["down_dims"] = [16, 32]
    (tmp_path / "ckpt_bad" / "config.json").write_text(json.dumps(cfg))
    return tmp_path


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _check(argv: list[str], needle: str, root: Path, capsys) -> None:
    before = _tree(root)
    capsys.readouterr()
    rc = cli.main(argv)
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert rc == 2, (argv, err)
    assert len(err) == 1 and err[0].startswith("ldmg"), (argv, err)
    assert "Traceback" not in err[0] and needle in err[0], (argv, err[0])
    assert _tree(root) == before, (argv, sorted(set(_tree(root)) - set(before)))


GENERATED = _cases()


@pytest.mark.parametrize(
    "argv,needle", [(a, n) for _, a, n in GENERATED], ids=[i for i, _, _ in GENERATED]
)
def test_generated_bad_inputs_are_one_line(bad_files, capsys, argv, needle):
    _check(argv, needle, bad_files, capsys)


@pytest.mark.parametrize("argv,needle", TABLE, ids=[" ".join(a)[:60] for a, _ in TABLE])
def test_the_issue_cases_are_one_line(bad_files, capsys, argv, needle):
    _check(argv, needle, bad_files, capsys)


def test_debug_shows_the_traceback_of_a_user_error(bad_files, capsys):
    assert cli.main(["cubes", "eval", "--layout", "list.json", "--out", "o", "--debug"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.strip().splitlines()[-1].startswith("ldmg cubes eval: error")
