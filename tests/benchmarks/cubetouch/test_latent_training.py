"""Training of phi and h_theta on a real (tiny) CubeTouch store: touch frames, the latent
cache and its windows, losses going down, checkpoints round-tripping, resume, the CLI."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ldmg.benchmarks.cubetouch.data.collect import collect
from ldmg.benchmarks.cubetouch.data.expert import box_distance
from ldmg.benchmarks.cubetouch.data.store import CubeDataset, CubeWindows
from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig
from ldmg.benchmarks.cubetouch.scorers.latent.io import (
    load_dynamics,
    load_encoder,
    load_latent_models,
)
from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS
from ldmg.benchmarks.cubetouch.training import latent as latent_train
from ldmg.benchmarks.cubetouch.training.latent import train_dynamics, train_encoder
from ldmg.benchmarks.cubetouch.training.latent_config import TrainDynamicsConfig, TrainEncoderConfig
from ldmg.benchmarks.cubetouch.training.latent_data import (
    LatentCache,
    LatentWindows,
    build_latent_cache,
    touch_states,
)
from ldmg.models.dynamics import DynamicsConfig

FAST = {"warmup_steps": 5, "log_every": 10, "progress": False, "val_fraction": 0.25}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("latent") / "tiny.zarr"
    collect(path, 64, seed=0, workers=1, shard_size=64, progress=False, paths_png=None)
    return str(path)


@pytest.fixture(scope="module")
def state_encoder(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("enc") / "state"
    cfg = TrainEncoderConfig(
        out=str(out), data=store, encoder=EncoderConfig(phi="state", latent_dim=10), frames=2000
    )
    train_encoder(cfg)
    return out / "model"


def _rows(out, split):
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["split"] == split]


def _dyn_cfg(out, store, encoder, **kw) -> TrainDynamicsConfig:
    z = load_encoder(encoder).latent_dim
    base = {
        "steps": 80,
        "batch_size": 64,
        "eval_every": 20,
        "checkpoint_every": 20,
        "val_windows": 200,
        "max_episodes": None,
        "lr": 3e-3,
        "dynamics": DynamicsConfig(latent_dim=z, hidden_dim=64, n_layers=2),
    }
    return TrainDynamicsConfig(out=str(out), data=store, encoder=str(encoder), **FAST | base | kw)


def test_touch_frames_are_the_contact_with_the_labelled_cube(store):
    ds = CubeDataset(store)
    eps = np.arange(ds.n_episodes)
    st, exact = touch_states(ds, eps)
    assert exact.all()
    for i in eps:
        d = box_distance(st["agent_pos"][i][None], st["cube_pos"][i], st["cube_angle"][i])[0]
        label = ds.labels[i]
        assert d[label] <= AGENT_RADIUS + 1e-6
        assert np.delete(d, label).min() > AGENT_RADIUS
        # one control step after the last stored frame
        last = ds.episode_ends[i] - 1
        assert np.linalg.norm(st["agent_pos"][i] - ds.agent_pos[last]) < 30


def test_latent_cache_and_windows(store, state_encoder, tmp_path):
    ds = CubeDataset(store)
    enc = load_encoder(state_encoder)
    episodes = np.arange(8, 20)
    cache = build_latent_cache(ds, episodes, enc, stride=3, progress=False)
    lengths = ds.episode_lengths[episodes]
    assert len(cache.latents) == int((-(-lengths // 3) + 1).sum())
    cache.save(tmp_path / "c.safetensors")
    again = LatentCache.load(tmp_path / "c.safetensors")
    assert torch.equal(again.latents, cache.latents) and again.matches(cache.meta)
    assert not again.matches({**cache.meta, "encoder_sha256": "other"})

    w = LatentWindows(cache, ds, np.arange(4, 12), n_frames=3)
    assert len(w) == int((-(-lengths[4:] // 3)).sum())
    idx = np.arange(len(w))
    b = w.gather(idx)
    assert np.all(b["step"] % 3 == 0) and set(b["episode"]) == set(episodes[4:])
    np.testing.assert_array_equal(b["label"], idx)
    g = ds.episode_starts[b["episode"]] + b["step"]
    torch.testing.assert_close(torch.from_numpy(b["obs"]), enc.encode_states(ds.full_state(g)))
    ref = CubeWindows(ds, episodes=np.array(sorted(set(b["episode"]))), action_horizon=16)
    by_global = {int(x): i for i, x in enumerate(ref._global)}
    chunks = ref.gather(np.array([by_global[int(x)] for x in g]))["action"]
    np.testing.assert_array_equal(b["action"], chunks)
    # the last target is the touch frame; path frames run forward in time
    rows = w.target_rows(idx)
    pos = np.searchsorted(cache.episodes, b["episode"])
    np.testing.assert_array_equal(rows[:, -1], cache.touch_rows(pos))
    assert np.all(np.diff(rows, axis=1) >= 0) and np.all(rows[:, 0] >= cache.offsets[pos])
    touch, _ = touch_states(ds, b["episode"])
    torch.testing.assert_close(w.targets(idx)[:, -1], enc.encode_states(touch))
    # the outcome candidates: the touch frames of the layout's four demos, own one at label
    cand, present, label = w.outcome_latents(idx)
    assert cand.shape == (len(idx), 4, 10)
    own = cand[torch.arange(len(idx)), label]
    torch.testing.assert_close(own[present[torch.arange(len(idx)), label]], w.targets(idx)[:, -1])


def test_image_encoder_trains_and_round_trips(store, tmp_path):
    out = tmp_path / "img"
    cfg = TrainEncoderConfig(
        out=str(out),
        data=store,
        encoder=EncoderConfig(image_size=32, latent_dim=8, width=8),
        steps=60,
        batch_size=32,
        lr=3e-3,
        frames=600,
        val_frames=96,
        eval_every=20,
        checkpoint_every=20,
        **FAST,
    )
    summary = train_encoder(cfg)
    losses = [r["loss"] for r in _rows(out, "train")]
    assert len(losses) == 6 and losses[-1] < 0.7 * losses[0]
    val = _rows(out, "val")
    assert len(val) == 3 and summary["best_step"] == max(val, key=lambda r: r["score"])["step"]
    enc = load_encoder(out / "model")
    assert enc.checkpoint["extra"]["standardizer"]["frames"] == 600
    assert float(enc.latent_scale) == pytest.approx(summary["standardizer"]["scale"])
    assert enc.checkpoint["extra"]["step"] == summary["best_step"]
    again = load_encoder(out / "model")
    st = CubeDataset(store).full_state(np.arange(0, 200, 7))
    torch.testing.assert_close(enc.encode_states(st), again.encode_states(st))
    with pytest.raises(ValueError, match="standardiser was not fitted"):
        load_encoder(out / "state")


@pytest.mark.parametrize("n_frames", [1, 4])
def test_dynamics_trains_and_round_trips(store, state_encoder, tmp_path, n_frames):
    out = tmp_path / f"dyn{n_frames}"
    z = load_encoder(state_encoder).latent_dim
    dyn = DynamicsConfig(latent_dim=z, n_frames=n_frames, hidden_dim=64, n_layers=2)
    summary = train_dynamics(_dyn_cfg(out, store, state_encoder, dynamics=dyn))
    losses = [r["loss"] for r in _rows(out, "train")]
    assert losses[-1] < 0.5 * losses[0]
    val = _rows(out, "val")
    assert {"acc_k0", "mse_k0", "acc_k90", "score"} <= set(val[0])
    assert summary["best_val"]["acc_k0"] == max(val, key=lambda r: r["score"])["acc_k0"]
    assert summary["data"]["val_layouts"] == 4 and summary["data"]["exact_touch_fraction"] == 1
    enc, model = load_latent_models(state_encoder, out / "model")
    assert model.config.variant == ("endpoint" if n_frames == 1 else "path")
    assert model.checkpoint["extra"]["encoder"]["sha256"] == enc.checkpoint["sha256"]
    assert not any(p.requires_grad for p in model.parameters())
    best = load_file(str(out / "model" / "model.safetensors"))
    for k, v in model.state_dict().items():
        assert torch.equal(v, best[k])
    # a finished run reruns as a no-op resume and reuses its latent cache
    again = train_dynamics(_dyn_cfg(out, store, state_encoder, dynamics=dyn))
    assert again["cache_seconds"] == 0 and again["steps"] == summary["steps"]


def test_dynamics_refuses_another_encoder(store, state_encoder, tmp_path):
    out = tmp_path / "d"
    train_dynamics(_dyn_cfg(out, store, state_encoder, steps=10, eval_every=10))
    other = tmp_path / "other"
    cfg = TrainEncoderConfig(
        out=str(other), data=store, encoder=EncoderConfig(phi="state", latent_dim=10), frames=50
    )
    train_encoder(cfg)
    with pytest.raises(ValueError, match="trained on the latents of encoder"):
        load_latent_models(other / "model", out / "model")
    wrong = _dyn_cfg(out, store, state_encoder, dynamics=DynamicsConfig(latent_dim=7))
    with pytest.raises(ValueError, match="latent_dim is 7"):
        train_dynamics(wrong)


class _Killed(Exception):
    pass


def test_dynamics_resume_after_kill_matches_uninterrupted(
    store, state_encoder, tmp_path, monkeypatch
):
    kw = {"steps": 50, "checkpoint_every": 20, "eval_every": 10}
    ref = tmp_path / "ref"
    train_dynamics(_dyn_cfg(ref, store, state_encoder, **kw))

    calls = {"n": 0}
    original = LatentWindows.gather

    def dying_gather(self, idx):
        if len(idx) == 64:  # the training batches (validation draws 200)
            calls["n"] += 1
            if calls["n"] > 47:
                raise _Killed
        return original(self, idx)

    run = tmp_path / "run"
    monkeypatch.setattr(LatentWindows, "gather", dying_gather)
    with pytest.raises(_Killed):
        train_dynamics(_dyn_cfg(run, store, state_encoder, **kw))
    monkeypatch.setattr(LatentWindows, "gather", original)
    assert json.loads((run / "state" / "train_state.json").read_text())["step"] == 40
    train_dynamics(_dyn_cfg(run, store, state_encoder, **kw))
    for name in ("model/model.safetensors", "state/train_state.safetensors"):
        a, b = load_file(str(ref / name)), load_file(str(run / name))
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name


def test_cli_and_pipeline(store, tmp_path, monkeypatch, capsys):
    enc_out, dyn_out = tmp_path / "e", tmp_path / "d"
    common = ["--data", store, "--no-progress", "--val-fraction", "0.25"]
    assert latent_train.main(["encoder", "--phi", "state", "--out", str(enc_out), *common]) == 0
    args = ["dynamics", "--encoder", str(enc_out / "model"), "--out", str(dyn_out), *common]
    args += ["--variant", "path", "--path-frames", "3", "--steps", "20", "--eval-every", "10"]
    args += ["--checkpoint-every", "10", "--log-every", "10", "--hidden-dim", "32"]
    args += ["--val-windows", "50", "--batch-size", "32"]
    assert latent_train.main(args) == 0
    model = load_dynamics(dyn_out / "model")
    assert model.config.n_frames == 3 and model.config.latent_dim == 10
    cfg = latent_train.build_config(
        ["dynamics", "--encoder", str(enc_out / "model"), "--variant", "path"]
    )
    assert cfg.out == "runs/latent/dynamics_state_path" and cfg.dynamics.n_frames == 4
    assert latent_train.main(["encoder", "--phi", "state", "--latent-dim", "4"]) == 2
    assert "latent_dim must be 10" in capsys.readouterr().err

    shipped = tmp_path / "assets"
    monkeypatch.setattr(latent_train, "LATENT_CHECKPOINTS", shipped)
    small = {"steps": 10, "eval_every": 10, "checkpoint_every": 10, "log_every": 10}
    timing = latent_train.run_all(
        store,
        str(tmp_path / "all"),
        phis=("state",),
        encoder_overrides={"frames": 100, "val_fraction": 0.25},
        dynamics_overrides={**small, "val_fraction": 0.25, "max_episodes": None},
        num_threads=1,
        render_workers=1,
        progress=False,
        do_ship=True,
    )
    assert set(timing) == {"encoder_state", "dynamics_state_endpoint", "dynamics_state_path"} | {
        "total"
    }
    load_latent_models(shipped / "encoder_state", shipped / "dynamics_state_path")
    assert (tmp_path / "all" / "cache_state_all.safetensors").is_file()


def test_run_all_uses_the_shipped_per_phi_h_theta_settings(tmp_path, monkeypatch):
    """``run_all`` trains h_theta as shipped (TRAINING.md): 3 x 256 on 12,000 episodes for
    the state latent, 4 x 512 on 40,000 for the image latent, one cache per (phi, episodes)."""
    seen: list[TrainDynamicsConfig] = []
    monkeypatch.setattr(latent_train, "train_encoder", lambda cfg, workers: None)
    monkeypatch.setattr(
        latent_train,
        "load_encoder",
        lambda d: argparse.Namespace(latent_dim=10 if "state" in str(d) else 32),
    )
    monkeypatch.setattr(latent_train, "train_dynamics", lambda cfg, w: seen.append(cfg) or {})
    latent_train.run_all("data.zarr", str(tmp_path), progress=False)
    by_name = {c.out.rsplit("/", 1)[-1]: c for c in seen}
    assert sorted(by_name) == [
        "dynamics_image_endpoint",
        "dynamics_image_path",
        "dynamics_state_endpoint",
        "dynamics_state_path",
    ]
    image, state = by_name["dynamics_image_path"], by_name["dynamics_state_endpoint"]
    assert (image.dynamics.hidden_dim, image.dynamics.n_layers) == (512, 4)
    assert (image.max_episodes, image.dynamics.latent_dim, image.dynamics.n_frames) == (
        40_000,
        32,
        4,
    )
    assert (state.dynamics.hidden_dim, state.dynamics.n_layers, state.max_episodes) == (
        256,
        3,
        12_000,
    )
    assert image.latent_cache == str(tmp_path / "cache_image_40000.safetensors")
    assert by_name["dynamics_image_endpoint"].latent_cache == image.latent_cache
    assert state.latent_cache == str(tmp_path / "cache_state_12000.safetensors")


def test_heldout_report_matches_training_validation(store, state_encoder, tmp_path, capsys):
    """``ldmg.benchmarks.cubetouch.training.latent_heldout`` rebuilds the run's held-out windows
    from the cache: its
    acc_k0 equals the selected step's, and the position bins partition the windows."""
    from ldmg.benchmarks.cubetouch.training import latent_heldout as heldout

    out = tmp_path / "d"
    summary = train_dynamics(_dyn_cfg(out, store, state_encoder, steps=40, max_episodes=32))
    cache = out / "latents.safetensors"
    kw = {"val_fraction": 0.25, "val_windows": 200}
    rep = heldout.evaluate(out / "model", cache, store, 32, **kw)
    assert rep["metrics"]["acc_k0"] == pytest.approx(summary["best_val"]["acc_k0"])
    assert rep["held_out"]["layouts"] == summary["data"]["val_layouts"]
    bins = rep["acc_k0_by_position"]
    assert len(bins) == 10 and sum(b["n"] for b in bins) == rep["held_out"]["windows"] == 200
    n_ok = sum(b["acc_k0"] * b["n"] for b in bins if b["n"])
    assert n_ok / 200 == pytest.approx(rep["metrics"]["acc_k0"])
    # a split whose held-out episodes the cache lacks, and a cache of another encoder
    with pytest.raises(ValueError, match="lacks"):
        heldout.evaluate(out / "model", cache, store, None, **kw)  # all 64 episodes
    args = ["--dynamics", str(out / "model"), "--latent-cache", str(cache), "--data", store]
    args += ["--max-episodes", "32", "--val-fraction", "0.25", "--val-windows", "200"]
    assert heldout.main([*args, "--out", str(tmp_path / "r.json")]) == 0
    assert "position 0.9-1.0" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["metrics"] == rep["metrics"]
    other = LatentCache.load(cache)
    other.meta = {**other.meta, "encoder_sha256": "0" * 64}
    other.save(tmp_path / "other.safetensors")
    assert heldout.main([*args[:3], str(tmp_path / "other.safetensors"), *args[4:]]) == 2
    assert "holds latents of encoder" in capsys.readouterr().err


def test_single_dynamics_run_defaults_to_the_phis_shipped_settings(tmp_path):
    """``ldmg cubes train-latent dynamics`` on an image encoder trains
    as shipped
    (4 x 512, 40,000 episodes) unless told otherwise; explicit flags win."""
    enc = tmp_path / "enc"
    enc.mkdir()
    (enc / "config.json").write_text(json.dumps({"config": {"latent_dim": 32, "phi": "image"}}))

    def cfg(*extra):
        return latent_train.build_config(["dynamics", "--encoder", str(enc), *extra])

    shipped = cfg()
    assert (shipped.dynamics.hidden_dim, shipped.dynamics.n_layers) == (512, 4)
    assert shipped.max_episodes == 40_000 and shipped.dynamics.latent_dim == 32
    mine = cfg("--hidden-dim", "128", "--max-episodes", "500")
    assert (mine.dynamics.hidden_dim, mine.dynamics.n_layers, mine.max_episodes) == (128, 4, 500)
