"""ldmg.integrations.lerobot: steering a LeRobot DiffusionPolicy through its own select_action.

Runs in the LeRobot environment (Python >= 3.12, ``make test-lerobot``); skipped where
lerobot is not installed (the main .venv). The policies are tiny, randomly initialised,
on a state-only config (robot state + environment state, no images).
"""

from __future__ import annotations

import functools
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

# No network: LeRobot and huggingface_hub read this when imported (lerobot-train below).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
pytest.importorskip("lerobot")

import json

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
from lerobot.policies.diffusion.processor_diffusion import (
    make_diffusion_pre_post_processors,
)

from ldmg import GuidanceConfig, GuidedDDIMSampler, LatentDynamicsScorer
from ldmg.integrations.lerobot import LeRobotCond, action_unnormalizer, load_policy, steer

ROOT = Path(__file__).resolve().parents[2]
STATE, ENV, DA = 3, 4, 2
STATS = {
    "observation.state": {"min": torch.full((STATE,), -1.0), "max": torch.full((STATE,), 1.0)},
    "observation.environment_state": {"min": torch.zeros(ENV), "max": torch.full((ENV,), 2.0)},
    "action": {"min": torch.tensor([-2.0, -1.0]), "max": torch.tensor([2.0, 3.0])},
}


def tiny(scheduler: str = "DDPM", seed: int = 0, n_action_steps: int = 4):
    """A random tiny DiffusionPolicy (horizon 8, UNet 16/32) and its pre/postprocessors."""
    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(ENV,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(DA,))},
        n_obs_steps=2,
        horizon=8,
        n_action_steps=n_action_steps,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        noise_scheduler_type=scheduler,
        num_inference_steps=10,
        device="cpu",
    )
    policy = DiffusionPolicy(cfg).eval()
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=STATS)
    return policy, pre, post


def observation(b: int, t: int) -> dict:
    g = torch.Generator().manual_seed(1000 + t)
    return {
        "observation.state": torch.rand(b, STATE, generator=g) * 2 - 1,
        "observation.environment_state": torch.rand(b, ENV, generator=g) * 2,
    }


def rollout(policy, pre, post, seed: int, steps: int = 8, b: int = 3) -> torch.Tensor:
    """``steps`` select_action calls from a fixed observation stream: (B, steps, Da) in
    action units (LeRobot's pre- and postprocessor around the policy)."""
    torch.manual_seed(seed)
    policy.reset()
    out = []
    for t in range(steps):
        out.append(post(policy.select_action(pre(observation(b, t)))))
    return torch.stack(out, dim=1)


class NeverCalled:
    def __call__(self, x, k, cond):
        raise AssertionError("an unguided steering called the scorer")


def end_point_scorer(target, obstacle, unnormalize, sigma: float = 1.0):
    """Analytic scorer: the last action of the chunk in action units, to a target point
    (d+) and an obstacle point (d_1), squared distances over sigma."""

    def last_action(z_t, x, k):
        return unnormalize(x)[:, -1]

    return LatentDynamicsScorer(
        last_action,
        positives=torch.tensor([target]),
        obstacles=[torch.tensor([obstacle])],
        sigma=sigma,
    )


@pytest.mark.parametrize("scheduler", ["DDPM", "DDIM"])
@pytest.mark.parametrize(
    "cfg",
    [GuidanceConfig(rule="ldmg", scale=0.0, repeats=1), GuidanceConfig(rule="none", repeats=1)],
    ids=["s0", "none"],
)
def test_unguided_steering_is_bit_identical_to_lerobot(scheduler, cfg):
    policy, pre, post = tiny(scheduler)
    for seed in (0, 1):
        ref = rollout(policy, pre, post, seed)
        with steer(policy, NeverCalled(), cfg) as st:
            steered = rollout(policy, pre, post, seed)
        after = rollout(policy, pre, post, seed)
        assert torch.equal(steered, ref)
        assert torch.equal(after, ref)
        assert st.scorer_calls == 0 and st.denoiser_calls == 2 * 10  # 2 chunks x 10 steps


def test_leaving_restores_the_policy():
    policy, _, _ = tiny("DDIM")
    sched, unet = policy.diffusion.noise_scheduler, policy.diffusion.unet
    keys = list(policy.state_dict())
    with steer(policy, NeverCalled(), GuidanceConfig(rule="none", repeats=3)):
        assert policy.diffusion.noise_scheduler is not sched
        assert list(policy.state_dict()) == keys
    assert policy.diffusion.noise_scheduler is sched and policy.diffusion.unet is unet
    assert not unet._forward_hooks


@pytest.mark.parametrize(
    "cfg",
    [
        GuidanceConfig(rule="ldmg", scale=1.5, repeats=2, repeat_mode="same_k"),
        GuidanceConfig(rule="additive", scale=2.0, repeats=3, repeat_mode="renoise"),
        GuidanceConfig(rule="perp_neg", scale=1.0, repeats=1, start=0.2, stop=0.7),
        GuidanceConfig(rule="ldmg", scale=3.0, repeats=2, max_grad_norm=0.5),
    ],
    ids=["same_k", "renoise", "window", "clip"],
)
def test_steered_ddim_policy_equals_ldmg_sampler(cfg):
    """With LeRobot's DDIM scheduler (100 train steps, 10 inference, squaredcos_cap_v2, clip
    1: ldmg's default schedule) the steered loop is ldmg's GuidedDDIMSampler on its UNet."""
    policy, _, post = tiny("DDIM")
    model = policy.diffusion
    unnorm = action_unnormalizer(post)
    scorer = end_point_scorer([1.5, 2.0], [0.0, 1.0], unnorm)
    b = 4
    state = torch.rand(b, 2, STATE + ENV, generator=torch.Generator().manual_seed(3))
    gc = state.flatten(1)
    noise = torch.randn(b, 8, DA, generator=torch.Generator().manual_seed(4))

    def unet(x, k, cond):
        return model.unet(x, k, global_cond=cond.global_cond)

    cond = LeRobotCond(gc, 2, STATE, unnorm)
    torch.manual_seed(5)
    want = GuidedDDIMSampler(guidance=cfg).sample(unet, cond, noise.shape, scorer, x_init=noise)
    with steer(policy, scorer, cfg, unnormalize=unnorm) as st, torch.no_grad():
        torch.manual_seed(5)
        got = model.conditional_sample(b, global_cond=gc, noise=noise)
    assert torch.allclose(got, want.actions, atol=1e-6, rtol=0)
    assert st.denoiser_calls == want.denoiser_calls
    assert st.scorer_calls == want.scorer_calls


def test_the_scorer_sees_normalised_chunks_and_lerobots_cond():
    policy, pre, post = tiny("DDIM")
    seen = []
    inner = end_point_scorer([0.0, 0.0], [1.0, 1.0], action_unnormalizer(post))

    def spy(x, k, cond):
        seen.append((x.detach().clone(), k.clone(), cond))
        return inner(x, k, cond)

    obs = pre(observation(2, 0))
    with steer(policy, spy, GuidanceConfig(rule="ldmg", repeats=1), action_unnormalizer(post)):
        torch.manual_seed(0)
        policy.select_action(obs)
    assert len(seen) == 10
    x, k, cond = seen[-1]
    assert x.shape == (2, 8, DA) and k.tolist() == [0, 0]
    assert isinstance(cond, LeRobotCond)
    # the queue holds the first observation twice: the state part of the conditioning
    assert torch.equal(cond.state, obs["observation.state"][:, None].expand(2, 2, STATE))
    assert torch.allclose(cond.actions(x), post(x))


def test_action_unnormalizer_is_the_postprocessor_and_differentiable():
    _, _, post = tiny()
    unnorm = action_unnormalizer(post)
    x = (torch.rand(5, 8, DA) * 2 - 1).requires_grad_(True)
    y = unnorm(x)
    assert torch.allclose(y, post(x.detach()))
    y.sum().backward()
    assert torch.allclose(x.grad[0, 0], torch.tensor([2.0, 2.0]))  # (max - min) / 2


TARGET = [1.5, 2.5]
RULES = ("positive", "additive", "perp_neg", "ldmg")


@functools.cache
def end_distances(scheduler: str, sigma: float, seeds: tuple[int, ...] = (0, 1, 2, 3)) -> dict:
    """Per seed (a fresh random policy each), the mean distance of the executed chunk's last
    action (7 actions: the chunk from the current observation on) to the target and to the
    obstacle, unguided ("none") and steered by each rule at s = 1, M = 1. The obstacle sits
    where that policy's unguided chunks end (their mean), the target away from it."""
    out = {name: [] for name in ("none", *RULES)}
    for seed in seeds:
        policy, pre, post = tiny(scheduler, seed=seed, n_action_steps=7)
        unnorm = action_unnormalizer(post)
        base = rollout(policy, pre, post, seed, steps=7)[:, -1]
        obstacle = base.mean(0)
        tgt = torch.tensor(TARGET)
        ends = {"none": base}
        for rule in RULES:
            scorer = end_point_scorer(TARGET, obstacle.tolist(), unnorm, sigma=sigma)
            with steer(policy, scorer, GuidanceConfig(rule=rule, repeats=1), unnormalize=unnorm):
                ends[rule] = rollout(policy, pre, post, seed, steps=7)[:, -1]
        for name, a in ends.items():
            out[name].append(
                ((a - tgt).norm(dim=-1).mean().item(), (a - obstacle).norm(dim=-1).mean().item())
            )
    return {name: torch.tensor(rows) for name, rows in out.items()}  # (seeds, 2)


@pytest.mark.parametrize("rule", RULES)
def test_every_rule_moves_the_chunk_end_to_the_target(rule):
    # measured (DDPM, sigma 1, 4 seeds): unguided 2.6-3.5 from the target, every rule 0.4-0.9
    d = end_distances("DDPM", 1.0)
    assert (d[rule][:, 0] < d["none"][:, 0] - 1.5).all(), d


@pytest.mark.parametrize("rule", ["additive", "perp_neg"])
def test_repelling_rules_end_farther_from_the_obstacle_than_positive_guidance(rule):
    # measured: additive 0.56-0.91, perp_neg 0.37-0.66 farther than positive-only guidance
    d = end_distances("DDPM", 1.0)
    assert (d[rule][:, 1] > d["positive"][:, 1] + 0.25).all(), d


def test_ldmg_far_from_the_obstacle_is_positive_guidance():
    # LDMG's modulation tends to the identity as d_j grows (Gamma -> inf): at the target the
    # chunk end is far from the obstacle, and LDMG ends where positive guidance does
    # (measured: within 0.16 of it in distance to the obstacle and to the target).
    d = end_distances("DDPM", 1.0)
    assert (d["ldmg"] - d["positive"]).abs().max() < 0.3, d


def test_ddim_policy_moves_to_the_target():
    # LeRobot's DDIM clips x0 but steps with the (guided) eps: a gradient large against
    # the clip range (sigma 1 here) overshoots, so a milder scorer (sigma 16); measured:
    # 0.7-1.9 closer than unguided over the 4 seeds.
    d = end_distances("DDIM", 16.0)
    assert (d["positive"][:, 0] < d["none"][:, 0] - 0.5).all(), d


def test_ddim_strong_gradient_overshoots_and_max_grad_norm_fixes_it():
    # sigma 1 under DDIM: every seed ends farther from the target than unguided (measured
    # +0.2 to +2.5); clipping g to norm 1 brings every seed closer (measured 0.33 to 2.0).
    far, clipped = [], []
    for seed in range(4):
        policy, pre, post = tiny("DDIM", seed=seed, n_action_steps=7)
        unnorm = action_unnormalizer(post)
        base = rollout(policy, pre, post, seed, steps=7)[:, -1]
        scorer = end_point_scorer(TARGET, base.mean(0).tolist(), unnorm, sigma=1.0)
        dist = []
        for clip in (None, 1.0):
            cfg = GuidanceConfig(rule="positive", repeats=1, max_grad_norm=clip)
            with steer(policy, scorer, cfg, unnormalize=unnorm):
                a = rollout(policy, pre, post, seed, steps=7)[:, -1]
            dist.append((a - torch.tensor(TARGET)).norm(dim=-1).mean().item())
        d0 = (base - torch.tensor(TARGET)).norm(dim=-1).mean().item()
        far.append(dist[0] - d0)
        clipped.append(d0 - dist[1])
    assert min(far) > 0.1 and min(clipped) > 0.2, (far, clipped)


def test_refusals():
    policy, _, _ = tiny()
    with pytest.raises(ValueError, match="strategy"):
        steer(policy, NeverCalled(), GuidanceConfig(strategy="best_of_n"))
    with pytest.raises(ValueError, match="needs a scorer"):
        steer(policy, None, GuidanceConfig(rule="ldmg", scale=1.0))
    with pytest.raises(ValueError, match="DiffusionPolicy"):
        steer(object(), None, GuidanceConfig(rule="none"))
    with (
        steer(policy, None, GuidanceConfig(rule="none")),
        pytest.raises(ValueError, match="already"),
    ):
        steer(policy, None, GuidanceConfig(rule="none")).attach()
    cfg = policy.config
    cfg.prediction_type = "sample"
    with pytest.raises(ValueError, match="prediction_type"):
        steer(DiffusionPolicy(cfg), None, GuidanceConfig(rule="none"))


def test_load_policy_round_trip(tmp_path):
    policy, pre, post = tiny("DDIM")
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    loaded, pre2, post2 = load_policy(tmp_path)
    assert torch.equal(rollout(loaded, pre2, post2, 0), rollout(policy, pre, post, 0))
    with pytest.raises(ValueError, match=r"config\.json"):
        load_policy(tmp_path / "missing")


def test_docs_steer_a_lerobot_policy_example_runs():
    text = (ROOT / "docs" / "guides" / "lerobot.md").read_text()  # the README links it
    section = text.split("# Steer a LeRobot policy", 1)[1]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr
    assert "steered closer to the target: True" in out.stdout


# --- ldmg cubes eval --policy lerobot:DIR (the CubeTouch evaluation adapter) --------------------

CUBE_STATS = {
    "observation.state": {"min": torch.full((2,), -1.0), "max": torch.full((2,), 1.0)},
    "observation.environment_state": {"min": torch.full((8,), -1.0), "max": torch.full((8,), 1.0)},
    # not the identity: the adapter's unnormalisation and its chained gradient matter
    "action": {"min": torch.tensor([-0.9, -0.8]), "max": torch.tensor([0.95, 0.7])},
}


def tiny_cube_policy(path: Path | None = None, seed: int = 0):
    """A random tiny DiffusionPolicy on CubeTouch's state observations (agent xy as
    observation.state, the four cubes' xy as observation.environment_state), DDIM 10 of 100
    steps, horizon 16 (the classifier's), 4 executed actions; saved to ``path`` when given."""
    torch.manual_seed(seed)
    cfg = DiffusionConfig(
        input_features={
            "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(2,)),
            "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(8,)),
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
        n_obs_steps=2,
        horizon=16,
        n_action_steps=4,
        down_dims=(16, 32),
        kernel_size=3,
        n_groups=4,
        diffusion_step_embed_dim=16,
        noise_scheduler_type="DDIM",
        num_inference_steps=10,
        device="cpu",
        push_to_hub=False,
    )
    policy = DiffusionPolicy(cfg).eval()
    pre, post = make_diffusion_pre_post_processors(cfg, dataset_stats=CUBE_STATS)
    if path is not None:
        for obj in (policy, pre, post):
            obj.save_pretrained(path)
    return policy, pre, post


def cube_obs(b: int, seed: int = 0) -> torch.Tensor:
    """(B, 2, 10) observation histories in the env's [-1, 1] frame."""
    return torch.rand(b, 2, 10, generator=torch.Generator().manual_seed(seed)) * 1.6 - 0.8


def test_eval_adapter_at_s0_is_lerobots_own_select_action(tmp_path):
    """Unguided through the adapter (s = 0, M = 1) = LeRobot's select_action from the same
    prior noise: the actions the env would execute, bit for bit."""
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    tiny_cube_policy(tmp_path)
    adapter = load_lerobot_policy(f"lerobot:{tmp_path}")
    policy, pre, post = adapter.policy, adapter.pre, adapter.post
    b = 5
    first = cube_obs(b)[:, :1].expand(b, 2, 10).contiguous()  # the runner's first history
    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule="ldmg", scale=0.0, repeats=1))
    out = adapter.predict_action(
        first, sampler=sampler, scorer=NeverCalled(), generator=torch.Generator().manual_seed(7)
    )
    assert out["action_pred"].shape == (b, 4, 2) and out["denoiser_calls"] == 10
    noise = torch.randn(b, 16, 2, generator=torch.Generator().manual_seed(7))
    policy.reset()
    step = {
        "observation.state": first[:, -1, :2],
        "observation.environment_state": first[:, -1, 2:],
    }
    own = torch.stack(
        [post(policy.select_action(pre(dict(step)), noise=noise)) for _ in range(4)], dim=1
    )
    assert torch.equal(out["action_pred"], own)
    # and the eval's unguided default (M = 4 same-k repeats at s = 0) makes 40 UNet calls
    none4 = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=4))
    assert adapter.predict_action(first, sampler=none4)["denoiser_calls"] == 40


def test_action_units_scorer_chains_the_gradient_through_the_unnormaliser():
    """ActionUnitsScorer(classifier scorer in action units) on the normalised chunk = the
    classifier scorer of classifier(obs, unnormalize(x), k) differentiated in x."""
    from ldmg import ClassifierScorer
    from ldmg.integrations.lerobot import ActionUnitsScorer

    _, _, post = tiny_cube_policy()
    unnorm = action_unnormalizer(post)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(16 * 2 + 20 + 1, 32), torch.nn.Tanh())
    head = torch.nn.Linear(32, 4)

    def classifier(obs, x, k):
        return head(net(torch.cat([obs.flatten(1), x.flatten(1), k[:, None].float()], 1)))

    obs = cube_obs(3)
    inner = ClassifierScorer(lambda x, k, cond: classifier(cond["obs"], x, k), 0, [1, 2, 3])
    direct = ClassifierScorer(lambda x, k, cond: classifier(obs, unnorm(x), k), 0, [1, 2, 3])
    x = torch.randn(3, 16, 2)
    k = torch.full((3,), 40)
    cond = LeRobotCond(torch.zeros(3, 20), 2, 2, unnorm)
    got = ActionUnitsScorer(inner, {"obs": obs})(x, k, cond)
    want = direct(x, k, cond)
    for name in ("d_pos", "f", "dist", "dist_grad", "posterior"):
        assert torch.allclose(getattr(got, name), getattr(want, name), atol=1e-6), name
    # the unnormaliser is not the identity here: the chain rule changed f
    plain = inner(unnorm(x), k, {"obs": obs})
    assert not torch.allclose(got.f, plain.f, atol=1e-4)


def test_eval_adapter_guided_moves_the_chunk_with_the_scorer(tmp_path):
    """Guided through the adapter: the scorer sees each call's raw obs history and the chunk
    in action units; the positive rule raises d+ of the executed chunk over unguided."""
    from ldmg import LatentDynamicsScorer
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    tiny_cube_policy(tmp_path)
    adapter = load_lerobot_policy(f"lerobot:{tmp_path}")
    obs = cube_obs(6, seed=2)
    seen = []
    target = torch.tensor([0.6, -0.5])

    def last_action(z_t, x, k):  # the last executed action: entry 1 + 3 of the chunk
        seen.append(z_t)
        return x[:, 4]

    scorer = LatentDynamicsScorer(
        last_action, positives=target[None], obstacles=[torch.tensor([[-0.6, 0.5]])], sigma=16.0
    )
    ends = {}
    for rule in ("none", "positive"):
        sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=1.0, repeats=2))
        out = adapter.predict_action(
            obs, sampler=sampler, scorer=scorer, generator=torch.Generator().manual_seed(3)
        )
        ends[rule] = (out["action_pred"][:, -1] - target).norm(dim=-1)
        assert out["denoiser_calls"] == 20
    assert seen and all(s["obs"] is obs for s in seen)  # the inner cond: the raw history
    assert ends["positive"].mean() < ends["none"].mean() - 0.1, ends


def test_ldmg_eval_runs_a_lerobot_checkpoint_end_to_end(tmp_path):
    """``ldmg cubes eval --policy lerobot:DIR``: a tiny cell per method with the shipped classifier
    as scorer; results.json records the LeRobot checkpoint."""
    import json

    from ldmg.cli import main

    ckpt = tmp_path / "pretrained_model"
    tiny_cube_policy(ckpt)
    out = tmp_path / "eval"
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--methods", "none,ldmg", "--runs", "3"]
    argv += ["--horizon", "10", "--policy", f"lerobot:{ckpt}", "--out", str(out)]
    assert main([*argv, "--no-progress", "--threads", "1"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert [c["method"] for c in res["cells"]] == ["none", "ldmg"]
    for c in res["cells"]:
        assert c["runs"] == 3 and sum(c["counts"].values()) == 3
    pol = res["config"]["checkpoints"]["policy"]
    assert pol["kind"] == "lerobot" and pol["path"] == str(ckpt)
    assert pol["config"]["type"] == "diffusion" and pol["config"]["n_action_steps"] == 4
    assert res["config"]["n_action_steps"] == 4
    assert (out / "table.md").read_text().count("LDMG") >= 1


def test_ldmg_eval_lerobot_errors_are_one_line(tmp_path, capsys):
    from ldmg.cli import main

    (tmp_path / "config.json").write_text('{"type": "act"}')
    tiny_cube_policy(tmp_path / "ok")
    cases = [
        ([f"lerobot:{tmp_path / 'missing'}"], "config.json"),
        ([f"lerobot:{tmp_path}"], "DiffusionPolicy"),
        ([f"lerobot:{tmp_path / 'ok'}", "--methods", "best_of_n"], "guidance rules only"),
        (
            [f"lerobot:{tmp_path / 'ok'}", "--scorer", "oracle"],
            "--scorer classifier or a scorer fit",
        ),
    ]
    for spec, word in cases:
        argv = [
            "cubes",
            "eval",
            "--layout",
            "cube_blockade",
            "--out",
            str(tmp_path / "o"),
            "--runs",
            "1",
        ]
        assert main([*argv, "--policy", *spec]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert err.startswith("ldmg cubes eval: error: --policy lerobot:") and word in err, err
    assert not (tmp_path / "o").exists()


# --- The user path: LeRobotDataset -> lerobot-train -> ldmg fit -> steer / ldmg cubes eval ------

# A few steps of each, on a model small enough for the shared machine.
TINY_TRAIN = {
    "steps": "2",
    "batch_size": "8",
    "save_freq": "2",
    "log_freq": "1",
    "policy.down_dims": "[16,32]",
    "policy.n_groups": "4",
    "policy.diffusion_step_embed_dim": "16",
}
TINY_FIT = ["--steps", "20", "--batch-size", "32", "--eval-every", "10", "--log-every", "10"]
TINY_FIT += ["--val-fraction", "0.25", "--group-key", "layout_id", "--no-progress"]


def ldmg(*argv) -> int:
    from ldmg.cli import main

    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def user_path(tmp_path_factory):
    """A tiny store (16 demonstrations) exported twice (state only; with 32 px images),
    a LeRobot DiffusionPolicy trained 2 steps by lerobot-train on it (the recipe's flags,
    offline, an empty HF_HOME), a classifier and a state-phi h_theta fit on it."""
    from ldmg.benchmarks.cubetouch.data.collect import collect
    from ldmg.integrations.lerobot.recipe import train_argv

    root = tmp_path_factory.mktemp("user_path")
    store = root / "cubes.zarr"
    collect(store, 16, seed=3, workers=1, shard_size=16, progress=False, paths_png=None)
    data, images = root / "cubes_lerobot", root / "cubes_lerobot_img"
    assert ldmg("cubes", "export-lerobot", "--data", store, "--out", data, "--no-progress") == 0
    argv = ["cubes", "export-lerobot", "--data", store, "--out", images, "--images"]
    assert ldmg(*argv, "--no-progress") == 0
    # lerobot-train is lerobot.scripts.lerobot_train:main; run in this process (offline:
    # HF_HUB_OFFLINE is set before lerobot is imported, at the top of this file)
    from lerobot.scripts import lerobot_train

    train = root / "train"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sys, "argv", ["lerobot-train", *train_argv(data, train, TINY_TRAIN)])
        lerobot_train.main()
    policy_dir = train / "checkpoints" / "last" / "pretrained_model_ema"
    clf = root / "scorer_clf"
    argv = ["fit", "classifier", "--dataset", data, "--label-key", "outcome", "--out", clf]
    assert ldmg(*argv, *TINY_FIT) == 0
    dyn = root / "scorer_dyn"
    argv = ["fit", "dynamics", "--dataset", data, "--phi", "state", "--label-key", "outcome"]
    assert ldmg(*argv, "--out", dyn, *TINY_FIT) == 0
    return {
        "root": root,
        "store": store,
        "data": data,
        "images": images,
        "policy": policy_dir,
        "clf": clf,
        "dyn": dyn,
    }


def test_export_is_a_lerobot_dataset_of_the_store(user_path):
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ldmg.benchmarks.cubetouch.data.store import CubeDataset
    from ldmg.benchmarks.cubetouch.sim.render import render_batch

    store = CubeDataset(user_path["store"])
    ds = LeRobotDataset("ldmg/cubetouch", root=user_path["images"])
    assert (ds.num_episodes, ds.num_frames, ds.fps) == (16, store.n_steps, 10)
    cols = ds.hf_dataset.with_format("numpy")[:]
    order = np.lexsort((cols["frame_index"], cols["episode_index"]))
    obs = store.state_obs()
    assert np.array_equal(cols["observation.state"][order], obs[:, :2])
    assert np.array_equal(cols["observation.environment_state"][order], obs[:, 2:])
    assert np.array_equal(cols["action"][order], store.action)
    ep = cols["episode_index"][order]
    assert np.array_equal(cols["outcome"][order].reshape(-1), store.labels[ep])
    assert np.array_equal(cols["layout_id"][order].reshape(-1), store.layout_ids[ep])
    frames = render_batch(store.agent_pos[:5], store.cube_pos[:5], store.cube_angle[:5], 32)
    assert np.array_equal(cols["observation.images.top"][order][:5], frames)
    item = ds[0]  # LeRobot's own item path (channel-first float image)
    assert item["observation.images.top"].shape == (3, 32, 32)
    meta = json.loads((user_path["images"] / "meta" / "ldmg.json").read_text())
    assert meta["outcome_names"] == ["blue", "red", "green", "yellow"] and meta["episodes"] == 16


def test_lerobot_train_recipe_runs_offline_and_loads_as_lerobot_dir(user_path):
    """lerobot-train (LeRobot's own entry point) with the recipe's flags, offline, on the
    exported dataset: the checkpoint is the recipe's policy, and its preprocessor normalises
    a frame as ldmg.integrations.lerobot.dataset.normalize does (the space ldmg fit works in)."""
    import huggingface_hub.constants
    import numpy as np

    from ldmg.integrations.lerobot.dataset import normalize, read_dataset
    from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

    assert huggingface_hub.constants.HF_HUB_OFFLINE  # no hub access was possible
    adapter = load_lerobot_policy(f"lerobot:{user_path['policy']}")
    cfg = adapter.policy.config
    assert (cfg.horizon, cfg.n_obs_steps, cfg.n_action_steps) == (16, 2, 14)
    assert (cfg.noise_scheduler_type, cfg.num_inference_steps, cfg.drop_n_last_frames) == (
        "DDIM",
        10,
        0,
    )
    assert str(cfg.normalization_mapping["ENV"].value) == "MIN_MAX"
    act = adapter.predict_action(cube_obs(2), generator=torch.Generator().manual_seed(0))
    assert act["action_pred"].shape == (2, 14, 2)
    keys = ["observation.state", "observation.environment_state"]
    data = read_dataset(user_path["data"], keys)
    frame = {k: torch.from_numpy(data.columns[k][:7]) for k in keys}
    got = adapter.pre(frame)
    for k in keys:
        want = normalize(data.columns[k][:7], data.stats[k], "min_max")
        assert np.allclose(got[k].numpy(), want, atol=1e-6), k


def test_docs_page_shows_the_recipe():
    from ldmg.integrations.lerobot.recipe import command

    page = (ROOT / "docs" / "guides" / "lerobot-path.md").read_text()
    assert command("data/cubes_lerobot", "runs/lerobot") in page


def _policy_and_cond(user_path):
    policy, pre, post = load_policy(user_path["policy"])
    obs = {
        "observation.state": torch.rand(4, 2, generator=torch.Generator().manual_seed(1)) - 0.5,
        "observation.environment_state": torch.rand(
            4, 8, generator=torch.Generator().manual_seed(2)
        )
        - 0.5,
    }
    return policy, pre, post, obs


def test_fitted_classifier_is_a_scorer_steer_takes(user_path):
    from ldmg.integrations.lerobot import load_scorer

    policy, pre, _post, obs = _policy_and_cond(user_path)
    scorer = load_scorer(user_path["clf"])
    scorer.check_policy(policy)
    assert scorer.classes == [0, 1, 2, 3] and (scorer.target, scorer.avoid) == (0, [1, 2, 3])
    seen = []

    def spy(x, k, cond):
        seen.append(scorer.observation(cond))
        return scorer(x, k, cond)

    batch = pre(dict(obs))
    with steer(policy, spy, GuidanceConfig(rule="ldmg", repeats=1)) as st:
        torch.manual_seed(0)
        policy.select_action(batch)
    assert st.scorer_calls == 10
    want = torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1)
    assert torch.allclose(seen[-1], want)  # the scorer reads the policy's normalised obs
    # positive guidance raises the classifier's log p(target) of the sampled chunk
    model, logp = scorer.model, {}
    for rule in ("none", "positive"):
        with steer(policy, scorer, GuidanceConfig(rule=rule, scale=2.0, repeats=1)):
            torch.manual_seed(0)
            chunk = policy.diffusion.conditional_sample(4, global_cond=_global_cond(policy, batch))
        k0 = torch.zeros(4, dtype=torch.long)
        logp[rule] = model.log_probs(want, chunk, k0)[:, 0].mean().item()
    assert logp["positive"] > logp["none"], logp


def _global_cond(policy, batch):
    keys = ("observation.state", "observation.environment_state")
    b = {k: batch[k][:, None].expand(batch[k].shape[0], 2, *batch[k].shape[1:]) for k in keys}
    return policy.diffusion._prepare_global_conditioning(b)


def test_fitted_dynamics_scorers_steer(user_path):
    """h_theta on each phi: the named state features, the autoencoder trained on the
    dataset's images (frames handed over with observe()), the policy's own encoder."""
    from ldmg.integrations.lerobot import load_scorer

    policy, pre, post, obs = _policy_and_cond(user_path)
    root = user_path["root"]
    img, pol = root / "scorer_img", root / "scorer_pol"
    base = ["fit", "dynamics", "--label-key", "outcome", *TINY_FIT]
    argv = [*base, "--dataset", user_path["images"], "--phi", "image", "--phi-steps", "10"]
    assert ldmg(*argv, "--latent-dim", "8", "--out", img) == 0
    argv = [*base, "--dataset", user_path["data"], "--phi", "policy"]
    assert ldmg(*argv, "--policy", user_path["policy"], "--out", pol) == 0
    for path in (user_path["dyn"], img, pol):
        scorer = load_scorer(path)
        scorer.check_policy(policy)
        if scorer.phi is not None:
            with pytest.raises(ValueError, match="observe"):
                scorer.latent(None)
            scorer.observe(torch.randint(0, 256, (4, 32, 32, 3), dtype=torch.uint8))
        with steer(policy, scorer, GuidanceConfig(rule="ldmg", repeats=1)) as st:
            torch.manual_seed(0)
            a = post(policy.select_action(pre(dict(obs))))
        assert a.shape == (4, 2) and st.scorer_calls == 10, path
        assert len(scorer.tensors["label_0"]) == 4  # the final frames of the 4 blue demos
    meta = json.loads((pol / "scorer.json").read_text())
    assert meta["phi"]["per_step_dim"] == 10  # a state policy encodes state + env state


def test_ldmg_eval_takes_a_fitted_scorer(user_path):
    out = user_path["root"] / "eval"
    argv = ["cubes", "eval", "--layout", "cube_blockade", "--methods", "none,ldmg", "--runs", "3"]
    argv += ["--horizon", "10", "--policy", f"lerobot:{user_path['policy']}"]
    argv += ["--scorer", user_path["clf"], "--out", out, "--no-progress", "--threads", "1"]
    assert ldmg(*argv) == 0
    res = json.loads((out / "results.json").read_text())
    assert [c["runs"] for c in res["cells"]] == [3, 3]
    sc = res["config"]["scorer"]
    assert sc["kind"] == "fitted_classifier" and sc["name"] == "scorer_clf"
    assert sc["sha256"] == json.loads((user_path["clf"] / "scorer.json").read_text())["sha256"]
    assert (sc["target"], sc["avoid"]) == (0, [1, 2, 3])  # cube_blockade: blue, avoid the rest


def test_bad_input_is_one_line_naming_the_key_or_shape(user_path, tmp_path, capsys):
    import shutil

    data, policy = user_path["data"], f"lerobot:{user_path['policy']}"
    (tmp_path / "empty").mkdir()
    bad_shape = tmp_path / "clf_h8"
    shutil.copytree(user_path["clf"], bad_shape)
    meta = json.loads((bad_shape / "scorer.json").read_text())
    (bad_shape / "scorer.json").write_text(json.dumps({**meta, "horizon": 8}))
    out = tmp_path / "out"
    fit = ["fit", "classifier", "--out", out, "--no-progress"]
    ev = ["cubes", "eval", "--layout", "cube_blockade", "--runs", "1", "--out", out]
    cases = [
        ([*fit, "--dataset", tmp_path / "empty", "--label-key", "outcome"], "not a LeRobotDataset"),
        ([*fit, "--dataset", data, "--label-key", "nope"], "'nope'"),
        ([*fit, "--dataset", data, "--label-key", "task_index"], "one class"),
        ([*fit, "--dataset", data, "--label-key", "outcome", "--target", "7"], "--target 7"),
        ([*ev, "--policy", policy, "--scorer", bad_shape], "(horizon, action_dim) (16, 2)"),
        ([*ev, "--scorer", user_path["clf"]], "needs --policy lerobot:DIR"),
    ]
    for argv, word in cases:
        assert ldmg(*argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and word in err, err
        assert not out.exists(), argv
