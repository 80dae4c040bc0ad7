"""The training loop: loss goes down, checkpoints round-trip, a killed run resumes to the
same result, configs are validated, and the CLI trains on a real (tiny) CubeTouch store."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from ldmg.benchmarks.cubetouch.training.recipes import train_classifier, train_policy
from ldmg.models import ClassifierConfig, PolicyConfig, load_classifier, load_policy
from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig
from ldmg.training.loop import lr_at
from ldmg.training.synthetic import synthetic_split

TINY_POLICY = PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)
FAST = {"warmup_steps": 5, "log_every": 10, "progress": False, "lr": 3e-3}


def _policy_cfg(out, **kw) -> TrainPolicyConfig:
    base = {"steps": 60, "batch_size": 32, "eval_every": 20, "checkpoint_every": 20}
    return TrainPolicyConfig(out=str(out), policy=TINY_POLICY, val_windows=64, **(FAST | base | kw))


def _clf_cfg(out, **kw) -> TrainClassifierConfig:
    base = {"steps": 100, "batch_size": 64, "eval_every": 20, "checkpoint_every": 20}
    return TrainClassifierConfig(
        out=str(out),
        classifier=ClassifierConfig(hidden_dim=32),
        val_windows=96,
        **FAST,
        **base | kw,
    )


def _rows(out, split="train"):
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]
    return [r for r in rows if r["split"] == split]


def test_policy_trains_and_checkpoint_round_trips(tmp_path):
    split = synthetic_split()
    summary = train_policy(_policy_cfg(tmp_path / "p"), split)
    assert summary["steps"] == 60 and summary["train_seconds"] > 0
    losses = [r["loss"] for r in _rows(tmp_path / "p")]
    assert len(losses) == 6 and losses[-1] < 0.8 * losses[0]
    policy = load_policy(tmp_path / "p" / "model")
    assert policy.checkpoint["extra"]["step"] == 60
    # the obs normaliser was fitted on the training windows
    obs = torch.as_tensor(split.train.obs).reshape(-1, 10)
    assert torch.equal(policy.obs_normalizer.min, obs.amin(0))
    assert torch.equal(policy.obs_normalizer.max, obs.amax(0))
    state = load_policy(tmp_path / "p" / "state")  # the periodic checkpoint is loadable too
    for k, v in policy.state_dict().items():
        assert torch.equal(v, state.state_dict()[k])


def test_classifier_trains_selects_best_and_logs_calibration(tmp_path):
    out = tmp_path / "c"
    summary = train_classifier(_clf_cfg(out), synthetic_split())
    val = _rows(out, "val")
    assert len(val) == 5 and {"acc_k0", "conf_k0", "ece_k90", "score"} <= set(val[0])
    best = max(val, key=lambda r: r["score"])
    assert summary["best_step"] == best["step"]
    clf = load_classifier(out / "model")
    assert clf.checkpoint["extra"]["step"] == best["step"]
    losses = [r["loss"] for r in _rows(out)]
    assert losses[-1] < losses[0]


class _Killed(Exception):
    pass


class _KillAfter:
    """Windows that raise on the n-th gather: a kill in the middle of training."""

    def __init__(self, windows, n):
        self.windows, self.n = windows, n

    def __len__(self):
        return len(self.windows)

    def gather(self, idx):
        self.n -= 1
        if self.n < 0:
            raise _Killed
        return self.windows.gather(idx)


def _strip_timing(rows):
    return [
        {k: v for k, v in r.items() if "seconds" not in k and k != "sec_per_step"} for r in rows
    ]


@pytest.mark.parametrize("kind", ["policy", "classifier"])
def test_resume_after_kill_matches_uninterrupted(tmp_path, kind):
    make, train = (_policy_cfg, train_policy) if kind == "policy" else (_clf_cfg, train_classifier)
    kw = {"steps": 50, "checkpoint_every": 20, "eval_every": 10}
    split = synthetic_split()
    ref = tmp_path / "ref"
    train(make(ref, **kw), split)

    run = tmp_path / "run"
    killed = synthetic_split()
    killed.train = _KillAfter(killed.train, 47)  # dies at step 48, last checkpoint at 40
    with pytest.raises(_Killed):
        train(make(run, **kw), killed)
    assert json.loads((run / "state" / "train_state.json").read_text())["step"] == 40
    train(make(run, **kw), synthetic_split())

    for name in ("model/model.safetensors", "state/train_state.safetensors"):
        a, b = load_file(str(ref / name)), load_file(str(run / name))
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), (name, k)
    for split_name in ("train", "val"):
        assert _strip_timing(_rows(ref, split_name)) == _strip_timing(_rows(run, split_name))


def test_resume_refuses_a_different_config(tmp_path):
    train_policy(_policy_cfg(tmp_path / "p", steps=20), synthetic_split())
    with pytest.raises(ValueError, match=r"different config \(fields \['lr'\]\)"):
        train_policy(_policy_cfg(tmp_path / "p", steps=20, lr=1e-2), synthetic_split())


def test_seed_determinism_and_seed_dependence(tmp_path):
    a = train_policy(_policy_cfg(tmp_path / "a", steps=20), synthetic_split())
    b = train_policy(_policy_cfg(tmp_path / "b", steps=20), synthetic_split())
    c = train_policy(_policy_cfg(tmp_path / "c", steps=20, seed=1), synthetic_split())
    assert a["steps"] == b["steps"] == c["steps"]
    wa, wb, wc = (load_file(str(tmp_path / d / "model" / "model.safetensors")) for d in "abc")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert not all(torch.equal(wa[k], wc[k]) for k in wa)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"steps": 0}, "steps"),
        ({"lr": 0.0}, "lr"),
        ({"batch_size": 1.5}, "batch_size"),
        ({"val_fraction": 0.95}, "val_fraction"),
        ({"checkpoint_every": 150, "log_every": 100}, "checkpoint_every"),
        ({"ema_max_decay": 1.5}, "ema_max_decay"),
    ],
)
def test_train_config_validation(kwargs, field):
    with pytest.raises(ValueError, match="^" + re.escape(field)):
        TrainPolicyConfig(**kwargs)
    with pytest.raises(ValueError, match="^" + re.escape(field)):
        TrainClassifierConfig(**kwargs)


def test_classifier_config_checks_eval_ks():
    with pytest.raises(ValueError, match=re.escape("eval_ks[1]")):
        TrainClassifierConfig(eval_ks=(0, 100))


def test_config_json_round_trip():
    cfg = TrainPolicyConfig(policy=PolicyConfig(down_dims=(32, 64)), max_episodes=10)
    assert TrainPolicyConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    ccfg = TrainClassifierConfig(classifier=ClassifierConfig(loss="softmax_ce"))
    assert TrainClassifierConfig.from_dict(json.loads(json.dumps(ccfg.to_dict()))) == ccfg
    with pytest.raises(ValueError, match="unknown"):
        TrainPolicyConfig.from_dict({"stepz": 3})


def test_lr_schedule_warmup_then_cosine():
    lrs = [lr_at(s, 1.0, 10, 110) for s in range(110)]
    assert lrs[0] == pytest.approx(0.1) and lrs[9] == pytest.approx(1.0)
    assert lrs[10] == pytest.approx(1.0) and lrs[60] == pytest.approx(0.5)
    assert np.all(np.diff(lrs[10:]) <= 0) and lrs[-1] < 1e-3


def test_cli_trains_on_a_tiny_store(tmp_path, capsys):
    from ldmg.benchmarks.cubetouch.data.collect import collect
    from ldmg.benchmarks.cubetouch.training import train as cli

    store = tmp_path / "cubes.zarr"
    collect(store, 16, seed=3, workers=1, shard_size=16, progress=False, paths_png=None)
    common = ["--data", str(store), "--steps", "10", "--batch-size", "16", "--log-every", "5"]
    common += ["--checkpoint-every", "5", "--eval-every", "5", "--val-fraction", "0.25"]
    common += ["--val-windows", "64", "--no-progress"]
    args = cli.parse(["policy", "--out", str(tmp_path / "p"), "--down-dims", "16,32", *common])
    assert cli.run(args) == 0
    policy = load_policy(tmp_path / "p" / "model")
    assert policy.config.down_dims == (16, 32)
    info = _rows(tmp_path / "p", "info")[0]
    assert info["val_layouts"] == 1 and info["train_layouts"] == 3  # disjoint layouts
    args = cli.parse(["classifier", "--out", str(tmp_path / "c"), "--loss", "softmax_ce", *common])
    assert cli.run(args) == 0
    assert load_classifier(tmp_path / "c" / "model").config.loss == "softmax_ce"
    from ldmg import cli as top

    assert (
        top.main(["cubes", "train", "policy", "--out", str(tmp_path / "p"), "--lr", "-1", *common])
        == 2
    )
    assert "--lr: lr must be" in capsys.readouterr().err


def test_cli_config_from_a_shipped_checkpoint_reproduces_its_training_config():
    from ldmg.benchmarks.cubetouch.training import train as cli
    from ldmg.models import default_classifier_path, default_policy_path
    from ldmg.models.io import read_config

    # Fields added after the shipped checkpoints were trained, at the values they trained with.
    added = {
        "policy": {"chunk_start": 0, "action_start": 0, "objective": "ddpm"},
        "classifier": {"chunk_start": 0},
    }
    added_top = {"policy": {"permute_cubes": False}, "classifier": {}}
    for what, path in (
        ("policy", default_policy_path()),
        ("classifier", default_classifier_path("softmax_ce")),
    ):
        cfg = cli.build_config([what, "--config", str(path / "config.json")])
        shipped = read_config(path)["extra"]["train_config"]
        expected = {
            **shipped,
            "protocol": None,
            **added_top[what],
            what: {**shipped[what], **added[what]},
        }
        assert cfg.to_dict() == expected
    assert (
        cli.build_config(
            ["classifier", "--config", str(path / "config.json"), "--steps", "7"]
        ).steps
        == 7
    )


def test_permute_cube_slots_permutes_whole_cubes_per_window():
    from ldmg.benchmarks.cubetouch.data.store import permute_cube_slots

    gen = torch.Generator().manual_seed(0)
    obs = torch.randn(600, 2, 10)
    action = torch.randn(600, 16, 2)
    out = permute_cube_slots({"obs": obs, "action": action}, gen)
    assert out["action"] is action
    assert torch.equal(out["obs"][..., :2], obs[..., :2])  # the agent stays first
    cubes, moved = obs[..., 2:].reshape(600, 2, 4, 2), out["obs"][..., 2:].reshape(600, 2, 4, 2)
    perms = set()
    for i in range(600):
        # each output slot holds one input cube, the same one in both frames
        match = (moved[i, :, :, None] == cubes[i, :, None, :]).all(-1).all(0)  # (4 out, 4 in)
        assert torch.equal(match.sum(1), torch.ones(4, dtype=torch.long))
        assert torch.equal(match.sum(0), torch.ones(4, dtype=torch.long))
        perms.add(tuple(match.int().argmax(1).tolist()))
    assert len(perms) == 24  # every permutation occurs in 600 draws
    again = permute_cube_slots({"obs": obs}, torch.Generator().manual_seed(0))
    assert torch.equal(again["obs"], out["obs"])
    with pytest.raises(ValueError, match="obs"):
        permute_cube_slots({"obs": torch.zeros(3, 2, 8)}, gen)


def test_permute_cubes_trains_on_permuted_windows_and_is_recorded(tmp_path, monkeypatch):
    import ldmg.benchmarks.cubetouch.training.recipes as cubes_train

    seen = []

    def spy(batch, gen):
        seen.append(batch["obs"].shape)
        return batch

    monkeypatch.setattr(cubes_train, "permute_cube_slots", spy)
    train_policy(_policy_cfg(tmp_path / "p", steps=20, permute_cubes=True), synthetic_split())
    assert len(seen) == 20  # once per training step, never for the validation batches
    cfg = json.loads((tmp_path / "p" / "config.json").read_text())
    assert cfg["permute_cubes"] is True
    seen.clear()
    train_policy(_policy_cfg(tmp_path / "q", steps=20), synthetic_split())
    assert seen == []


def test_permute_cubes_needs_the_state_observation():
    image = PolicyConfig(obs_type="image", obs_dim=2)
    with pytest.raises(ValueError, match=r"^permute_cubes"):
        TrainPolicyConfig(policy=image, permute_cubes=True)
    with pytest.raises(ValueError, match=r"^permute_cubes"):
        TrainPolicyConfig(permute_cubes=1)
