"""CALVIN's image phi on tiny data: static-camera rendering (shape, determinism, the state
is what is drawn), the frames command (resume), the autoencoder's round trip on tiny frames,
h_theta's image windows, the image scorer's gradient to the chunk, and a tiny evaluation
with --phi image that writes results.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from ldmg.benchmarks.calvin.sim.scene import INITIAL_JOINTS


def _state(door=0.0, led=0.0):
    robot = np.zeros(15)
    robot[6] = 0.08
    robot[7:14] = INITIAL_JOINTS
    scene = np.array([door, 0.0, 0.0, 0.0, 0.0, led])
    return robot, scene


def test_render_shape_determinism_and_state():
    from ldmg.benchmarks.calvin.sim.render import StaticRenderer

    r = StaticRenderer(32)
    a_r, a_s = _state()
    b_r, b_s = _state(door=0.28, led=1.0)
    frames = r.render(np.stack([a_r, b_r, a_r]), np.stack([a_s, b_s, a_s]))
    assert frames.shape == (3, 3, 32, 32) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[0], frames[2])  # the same state, the same pixels
    assert (frames[0] != frames[1]).any()  # the door and the LED are drawn
    other = StaticRenderer(32)  # another client renders the same frame
    np.testing.assert_array_equal(other.render(a_r, a_s)[0], frames[0])
    obs = np.concatenate([a_r, a_s])[None]
    np.testing.assert_array_equal(r.render_obs(obs)[0], frames[0])
    r.close()
    other.close()


def test_encoder_round_trip_and_config_errors():
    from ldmg.benchmarks.calvin.models.image_phi import (
        CalvinImageEncoder,
        ImageEncoderConfig,
        encode_frames,
    )

    with pytest.raises(ValueError, match="image_size"):
        ImageEncoderConfig(image_size=48)
    torch.manual_seed(0)
    enc = CalvinImageEncoder(ImageEncoderConfig(image_size=16, latent_dim=4, width=4))
    frames = np.random.default_rng(0).integers(0, 256, (6, 3, 16, 16), dtype=np.uint8)
    x = torch.from_numpy(frames)
    opt = torch.optim.Adam(enc.parameters(), 1e-2)
    first = float(enc.reconstruction_loss(x).detach())
    for _ in range(30):
        opt.zero_grad()
        loss = enc.reconstruction_loss(x)
        loss.backward()
        opt.step()
    assert float(loss.detach()) < first
    stats = enc.fit_standardizer(encode_frames(enc, frames, raw=True))
    z = encode_frames(enc, frames)
    assert z.shape == (6, 4) and stats["frames"] == 6
    assert abs(float(z.pow(2).sum(-1).mean()) - 1.0) < 1e-3  # standardised: E||phi||^2 = 1


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """7 scripted demos, their frames at 16 px, phi, h_theta and a policy (3 steps each)."""
    from ldmg.benchmarks.calvin.data.collect import CollectConfig, collect
    from ldmg.benchmarks.calvin.data.frames import FramesConfig, render_frames
    from ldmg.benchmarks.calvin.models.image_phi import ImageEncoderConfig
    from ldmg.benchmarks.calvin.training.image import (
        CalvinTrainEncoderConfig,
        CalvinTrainImageDynamicsConfig,
        train_encoder,
        train_image_dynamics,
    )
    from ldmg.benchmarks.calvin.training.recipes import CalvinTrainPolicyConfig, train_policy
    from ldmg.models.dynamics import DynamicsConfig

    root = tmp_path_factory.mktemp("calvin_image")
    data = root / "play.zarr"
    collect(CollectConfig(episodes=7, shard_size=7, workers=1, out=data, progress=False))
    frames = root / "frames"
    fr = render_frames(
        FramesConfig(data=data, out=frames, size=16, stride=8, part_size=4, progress=False)
    )
    common = {
        "steps": 3,
        "batch_size": 8,
        "log_every": 1,
        "eval_every": 1,
        "checkpoint_every": 1,
        "val_fraction": 0.3,
        "progress": False,
        "warmup_steps": 1,
    }
    enc_cfg = ImageEncoderConfig(image_size=16, latent_dim=4, width=4)
    e = train_encoder(
        CalvinTrainEncoderConfig(data=str(frames), out=str(root / "enc"), encoder=enc_cfg, **common)
    )
    d = train_image_dynamics(
        CalvinTrainImageDynamicsConfig(
            data=str(data),
            frames=str(frames),
            encoder=str(root / "enc" / "model"),
            out=str(root / "dyn"),
            dynamics=DynamicsConfig(latent_dim=4, action_dim=7, horizon=16, hidden_dim=16),
            val_windows=16,
            **common,
        )
    )
    p = train_policy(
        CalvinTrainPolicyConfig(data=str(data), out=str(root / "policy"), val_windows=16, **common)
    )
    return {"root": root, "data": data, "frames": frames, "fr": fr, "enc": e, "dyn": d, "p": p}


def test_frames_resume_and_windows(tiny):
    from ldmg.benchmarks.calvin.data.frames import FramesConfig, load_frames, render_frames
    from ldmg.benchmarks.calvin.data.windows import load_play
    from ldmg.benchmarks.calvin.training.image import ImageWindows

    fr = load_frames(tiny["frames"])
    play = load_play(tiny["data"])
    lengths = np.diff(np.concatenate([[0], play["ends"]]))
    # every 8th step of each episode plus its last frame
    assert len(fr["ep"]) == sum(len(range(0, n, 8)) + 1 for n in lengths)
    assert fr["frames"].shape[1:] == (3, 16, 16) and tiny["fr"]["frames_this_call"] == len(fr["ep"])
    again = render_frames(
        FramesConfig(
            data=tiny["data"], out=tiny["frames"], size=16, stride=8, part_size=4, progress=False
        )
    )
    assert again["frames_this_call"] == 0  # resumed: every part was there
    with pytest.raises(FileExistsError):
        render_frames(FramesConfig(data=tiny["data"], out=tiny["frames"], size=32, progress=False))
    lat = np.arange(len(fr["ep"]), dtype=np.float32)[:, None].repeat(2, 1)
    w = ImageWindows(play, fr, lat, np.arange(7))
    b = w.gather(np.arange(len(w)))
    assert b["obs"].shape == (len(w), 2, 21) and b["action"].shape == (len(w), 16, 7)
    for i in range(len(w)):  # the target is the frame 16 steps on, or the episode's last
        e, t = w.ep[i], w.t[i]
        want = min(t + 16, lengths[e])
        j = int(np.flatnonzero((fr["ep"] == e) & (fr["t"] == want))[0])
        assert b["target"][i, 0] == j and b["phi_t"][i, 0] == w.row[i]


def test_image_models_train_and_load(tiny):
    from ldmg.benchmarks.calvin.models.image_phi import load_encoder
    from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND
    from ldmg.models.io import load_checkpoint

    enc = load_encoder(tiny["root"] / "enc" / "model")
    assert enc.config.image_size == 16 and tiny["enc"]["steps"] == 3
    assert "val_mse" in enc.checkpoint["extra"]
    dyn = load_checkpoint(tiny["root"] / "dyn" / "model", DYNAMICS_KIND)
    assert dyn.checkpoint["extra"]["encoder"]["sha256"] == enc.checkpoint["sha256"]


def test_image_scorer_gradient_flows_to_the_chunk(tiny):
    from ldmg.benchmarks.calvin.evaluation.rollout import make_scorer
    from ldmg.benchmarks.calvin.models.image_phi import ImagePhi, load_encoder, renderer_for
    from ldmg.benchmarks.calvin.training.recipes import DYNAMICS_KIND
    from ldmg.models.io import load_checkpoint

    enc = load_encoder(tiny["root"] / "enc" / "model")
    dyn = load_checkpoint(tiny["root"] / "dyn" / "model", DYNAMICS_KIND)
    phi = ImagePhi(enc, renderer_for(16))
    g = torch.Generator().manual_seed(0)
    sets = {
        k: torch.randn(3, 4, generator=g)
        for k in ("door_open", "door_close", "switch_on", "button_on")
    }
    scorer = make_scorer(dyn, sets, alpha=1.0, encoder=phi)
    r, s = _state()
    obs = torch.as_tensor(np.concatenate([r, s]), dtype=torch.float32)[None, None].repeat(2, 2, 1)
    cond = {"obs": obs}
    x = 0.1 * torch.randn(2, 16, 7, generator=g)
    out = scorer(x, torch.tensor([10, 10]), cond)
    assert out.f.shape == (2, 112) and torch.isfinite(out.f).all() and out.f.abs().sum() > 0
    assert out.dist_grad.shape == (2, 2, 112) and out.dist_grad.abs().sum() > 0
    scorer(x, torch.tensor([5, 5]), cond)  # the same re-plan: no new render
    assert phi.frames == 2


def test_eval_tiny_with_image_phi_writes_results(tiny, tmp_path):
    from ldmg.benchmarks.calvin.evaluation.evaluate import EvalConfig, run_eval
    from ldmg.benchmarks.calvin.evaluation.rollout import build_image_guidance_sets
    from ldmg.benchmarks.calvin.models.image_phi import load_encoder

    enc_dir = tiny["root"] / "enc" / "model"
    sets = tmp_path / "sets.json"
    sets.write_text(json.dumps(build_image_guidance_sets(load_encoder(enc_dir), n=1, seed=3)))
    cfg = EvalConfig(
        methods=("none", "ldmg"),
        runs=2,
        seeds=(0,),
        out=tmp_path / "ev",
        horizon=4,
        repeats=1,
        phi="image",
        policy=tiny["root"] / "policy" / "model",
        dynamics=tiny["root"] / "dyn" / "model",
        encoder=enc_dir,
        sets=sets,
        figure=False,
        progress=False,
    )
    res = run_eval(cfg)
    assert res["complete"] and res["cells"] == 2
    data = json.loads((cfg.out / "results.json").read_text())
    assert data["config"]["phi"] == "image"
    assert len(data["config"]["models"]["encoder"]["sha256"]) == 64
    ldmg = next(c for c in data["cells"] if c["method"] == "ldmg")
    assert ldmg["phi_frames_rendered"] >= 2 and sum(ldmg["counts"].values()) == 2
    assert (cfg.out / "table.md").read_text().startswith("phi = image")
    with pytest.raises(ValueError, match="encoder"):
        EvalConfig(encoder=enc_dir)  # --encoder without --phi image
