"""--overwrite deletes a store only when this project wrote it; partial outputs stay marked."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldmg.benchmarks.calvin.data import collect as calvin_collect
from ldmg.benchmarks.cubetouch.data import collect as cubes_collect
from ldmg.harness.shards import (
    STORE_MARKER,
    check_store_target,
    is_store,
    remove_shards,
    remove_store,
    write_replay_store,
)

COLLECTS = [
    (cubes_collect.main, ["--episodes", "4", "--no-progress", "--paths-png", ""]),
    (calvin_collect.main, ["--episodes", "1", "--no-progress"]),
]


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


@pytest.mark.parametrize("main,flags", COLLECTS)
def test_overwrite_never_deletes_a_directory_the_tool_did_not_make(tmp_path, capsys, main, flags):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    before = _tree(tmp_path)
    assert main([*flags, "--out", str(mine), "--overwrite"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--out" in err and STORE_MARKER in err, err
    assert (mine / "thesis.tex").read_text() == "years of work"
    assert _tree(tmp_path) == before  # no .tmp, no .shards


@pytest.mark.parametrize("main,flags", COLLECTS)
def test_a_file_as_out_is_one_line_and_leaves_nothing_behind(tmp_path, capsys, main, flags):
    f = tmp_path / "notes.txt"
    f.write_text("keep")
    for extra in ([], ["--overwrite"]):
        assert main([*flags, "--out", str(f), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--out" in err and "not a directory" in err
    assert f.read_text() == "keep" and _tree(tmp_path) == ["notes.txt"]


def test_stores_carry_a_marker_and_old_stores_are_recognised(tmp_path):
    ends = np.array([2, 3])
    data = {"x": np.zeros((3, 2))}
    write_replay_store(tmp_path / "s.zarr", data, ends, attrs={"format": "ldmg-cubes"})
    store = tmp_path / "s.zarr"
    assert is_store(store) and json.loads((store / STORE_MARKER).read_text())["written_by"]
    # A store written before the marker existed is known by its zarr attributes.
    (store / STORE_MARKER).unlink()
    assert is_store(store)
    check_store_target(store, overwrite=True)
    write_replay_store(store, data, ends, attrs={"params": {}, "skills": [], "outcomes": []})
    (store / STORE_MARKER).unlink()
    assert is_store(store)  # an old CALVIN play store
    remove_store(store)
    assert not store.exists()
    # A zarr group that is not ours is not a store of this project.
    other = tmp_path / "other.zarr"
    other.mkdir()
    (other / "zarr.json").write_text(json.dumps({"attributes": {"format": "x"}}))
    assert not is_store(other)
    with pytest.raises(ValueError, match="not a store"):
        remove_store(other)
    with pytest.raises(ValueError, match="did not write"):
        check_store_target(other, overwrite=True)
    assert (other / "zarr.json").exists()


def test_a_foreign_tmp_or_shards_directory_is_refused_and_kept(tmp_path):
    for side in ("s.zarr.tmp", "s.zarr.shards"):
        d = tmp_path / side
        d.mkdir()
        (d / "photo.jpg").write_text("x")
        with pytest.raises(ValueError, match="not this tool's"):
            check_store_target(tmp_path / "s.zarr", overwrite=True)
        assert (d / "photo.jpg").exists()
        (d / "photo.jpg").unlink()
        d.rmdir()
    # Removing a shard directory removes only the shard files and the manifest.
    shards = tmp_path / "s.zarr.shards"
    shards.mkdir()
    for name in ("manifest.json", "shard_00000.npz", "notes.md"):
        (shards / name).write_text("x")
    remove_shards(shards)
    assert _tree(shards) == ["notes.md"]
    (shards / "notes.md").unlink()
    remove_shards(shards)
    assert not shards.exists()
