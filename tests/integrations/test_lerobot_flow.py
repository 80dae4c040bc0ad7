"""LeRobot flow-matching policies steered through their integration (issue 30, part 4):
a tiny random ``multi_task_dit`` with ``objective="flow_matching"``, built offline (its CLIP
text encoder is a tiny random ``CLIPTextModel`` saved to a local path whose name contains
"clip", with a tiny CLIPTokenizer beside it for LeRobot's preprocessor; no hub weights).

Runs in the LeRobot environment (``make test-lerobot``); skipped where LeRobot or
transformers is missing.
"""

from __future__ import annotations

import contextlib
import json

import pytest
import torch

pytest.importorskip("lerobot")
pytest.importorskip("transformers")

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.multi_task_dit.configuration_multi_task_dit import MultiTaskDiTConfig
from lerobot.policies.multi_task_dit.modeling_multi_task_dit import MultiTaskDiTPolicy
from lerobot.policies.multi_task_dit.processor_multi_task_dit import (
    make_multi_task_dit_pre_post_processors,
)
from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

from ldmg import FlowConfig, GuidanceConfig, GuidedFlowSampler, LatentDynamicsScorer
from ldmg.integrations.lerobot import (
    ActionUnitsScorer,
    LeRobotCond,
    action_unnormalizer,
    steer,
    steer_flow,
)

STATE, DA, HORIZON, STEPS = 3, 2, 8, 6


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    """A tiny random CLIP text model saved where ``from_pretrained`` finds it offline."""
    path = tmp_path_factory.mktemp("enc") / "tiny-clip"
    torch.manual_seed(0)
    text = CLIPTextConfig(
        vocab_size=64,
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=16,
        projection_dim=16,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    CLIPTextModel(text).save_pretrained(path)
    # and a tiny CLIP tokenizer beside it (LeRobot's preprocessor loads one by the same name):
    # the special tokens and the 26 letters; anything else is <|endoftext|>
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    vocab.update({c + "</w>": 2 + i for i, c in enumerate("abcdefghijklmnopqrstuvwxyz")})
    (path.parent / "vocab.json").write_text(json.dumps(vocab))
    (path.parent / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(str(path.parent / "vocab.json"), str(path.parent / "merges.txt")).save_pretrained(
        path
    )
    return str(path)


def tiny_dit(clip_dir: str, seed: int = 0, **overrides) -> MultiTaskDiTPolicy:
    """A random tiny multi_task_dit (state-only, horizon 8, one 32-wide layer), flow matching."""
    torch.manual_seed(seed)
    state = PolicyFeature(type=FeatureType.STATE, shape=(STATE,))
    kwargs: dict = {
        "objective": "flow_matching",
        "n_obs_steps": 2,
        "horizon": HORIZON,
        "n_action_steps": 4,
        "hidden_dim": 32,
        "num_layers": 1,
        "num_heads": 2,
        "timestep_embed_dim": 16,
        "num_integration_steps": STEPS,
        "dropout": 0.0,
        "text_encoder_name": clip_dir,
        "vision_encoder_name": clip_dir,
        "tokenizer_max_length": 16,
        "input_features": {"observation.state": state},
        "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(DA,))},
        "device": "cpu",
    }
    kwargs.update(overrides)
    policy = MultiTaskDiTPolicy(MultiTaskDiTConfig(**kwargs)).eval()
    # AdaLN-Zero starts every block as the identity (zero gates): give the random policy a
    # velocity that depends on x, t and the conditioning, as a trained one's does
    with torch.no_grad():
        for block in policy.noise_predictor.transformer_blocks:
            block.adaLN_modulation[-1].weight.normal_(0.0, 0.2)
    return policy


@pytest.fixture(scope="module")
def policy(clip_dir):
    return tiny_dit(clip_dir)


def batch(b: int = 3) -> dict:
    """Normalised state-only observations plus pre-tokenised task tokens (what LeRobot's
    preprocessor would hand the policy)."""
    g = torch.Generator().manual_seed(7)
    return {
        "observation.state": torch.rand(b, STATE, generator=g) * 2 - 1,
        "observation.language.tokens": torch.tensor([[0, 5, 9, 1]] * b),
        "observation.language.attention_mask": torch.ones(b, 4, dtype=torch.bool),
    }


def noise(b: int = 3) -> torch.Tensor:
    return torch.randn(b, HORIZON, DA, generator=torch.Generator().manual_seed(11))


class NeverCalled:
    def __call__(self, x, k, cond):
        raise AssertionError("an unguided steering called the scorer")


def end_scorer(target):
    """Analytic scorer: the last action the policy executes from the chunk (horizon index
    n_obs_steps - 1 + n_action_steps - 1 = 4, normalised units) to a target point (d+); a far
    obstacle (d_1)."""
    return LatentDynamicsScorer(
        lambda z_t, x, k: x[:, 4],
        positives=torch.tensor([target]),
        obstacles=[torch.tensor([[9.0, 9.0]])],
        sigma=1.0,
    )


def chunk(policy, cfg=None, scorer=None, inference=False, **kw) -> torch.Tensor:
    """The 4 actions of one chunk through ``select_action`` (LeRobot's queues) from the fixed
    noise, (B, 4, Da), steered by ``cfg`` when given."""
    ctx = torch.inference_mode() if inference else torch.no_grad()
    steering = None if cfg is None else steer_flow(policy, scorer, cfg, **kw)
    policy.reset()
    with steering if steering is not None else contextlib.nullcontext(), ctx:
        out = torch.stack([policy.select_action(batch(), noise=noise()) for _ in range(4)], 1)
    if steering is not None:
        assert steering.denoiser_calls >= STEPS
    return out


@pytest.mark.parametrize(
    "cfg",
    [GuidanceConfig(rule="ldmg", scale=0.0, repeats=1), GuidanceConfig(rule="none", repeats=1)],
    ids=["s0", "none"],
)
def test_unguided_flow_steering_is_bit_identical_to_lerobot(policy, cfg):
    want = chunk(policy)
    got = chunk(policy, cfg, NeverCalled())
    assert torch.equal(got, want)
    # and through select_action's queues and LeRobot's own prior noise, under inference mode
    obs = {k: v[:1] for k, v in batch().items()}
    runs = []
    for steered in (False, True):
        torch.manual_seed(5)
        policy.reset()
        st = steer_flow(policy, NeverCalled(), cfg) if steered else None
        with st if st is not None else contextlib.nullcontext(), torch.inference_mode():
            runs.append(torch.stack([policy.select_action(dict(obs)) for _ in range(6)]))
        if steered:
            assert st.denoiser_calls == 2 * STEPS and st.scorer_calls == 0  # two chunks
    assert torch.equal(runs[0], runs[1])
    assert "_euler_integrate" not in vars(policy.objective)  # leaving restored LeRobot's


def test_steered_policy_is_the_flow_sampler_on_its_velocity_model(policy):
    # guided: the chunk LeRobot returns is GuidedFlowSampler's on the noise predictor and
    # LeRobot's conditioning and grid (start = n_obs_steps - 1 of the horizon)
    cfg = GuidanceConfig(rule="positive", scale=0.5, repeats=2, repeat_mode="renoise")
    scorer = end_scorer([0.8, -0.8])
    torch.manual_seed(3)
    got = chunk(policy, cfg, scorer)
    with torch.no_grad():
        cond_vec = policy.observation_encoder.encode(
            {
                **batch(),
                "observation.state": batch()["observation.state"][:, None].expand(-1, 2, -1),
            }
        )
    cond = LeRobotCond(cond_vec, 2, STATE)
    grid = torch.linspace(0, 1, STEPS + 1).tolist()
    sampler = GuidedFlowSampler(FlowConfig(num_steps=STEPS), cfg, times=grid)
    torch.manual_seed(3)
    out = sampler.sample(
        lambda x, t, c: policy.noise_predictor(x, t, conditioning_vec=c.global_cond),
        cond,
        (3, HORIZON, DA),
        scorer=scorer,
        x_init=noise(),
    )
    assert torch.allclose(got, out.actions[:, 1:5], atol=1e-6)
    assert not torch.allclose(got, chunk(policy), atol=1e-3)


@pytest.mark.parametrize("score_on", ["x1_hat", "x"])
def test_guidance_moves_the_chunk_end_to_the_target_under_inference_mode(policy, score_on):
    target = torch.tensor([1.5, -1.5])
    base = chunk(policy)
    cfg = GuidanceConfig(rule="positive", scale=1.0, repeats=1)
    st = steer_flow(policy, end_scorer(target.tolist()), cfg, score_on=score_on)
    moved = chunk(policy, cfg, end_scorer(target.tolist()), inference=True, score_on=score_on)
    with st, torch.inference_mode():
        policy.select_action(batch(), noise=noise())
    assert st.scorer_calls == STEPS - 1  # every step but the first (tau = 0, w infinite)
    d0, d1 = (base[:, -1] - target).norm(dim=-1), (moved[:, -1] - target).norm(dim=-1)
    assert (d1 < d0 - 0.05).all(), (d0, d1)


def test_non_flow_policies_are_refused_in_one_line(clip_dir, policy):
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    ddpm = DiffusionPolicy(
        DiffusionConfig(
            input_features={
                "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(3,)),
                "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(4,)),
            },
            output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
            down_dims=(16, 32),
            n_groups=4,
            diffusion_step_embed_dim=16,
            device="cpu",
        )
    )
    cfg = GuidanceConfig(rule="none")
    for bad, match in [
        (ddpm, r"^policy must be a LeRobot flow-matching policy .*got DiffusionPolicy$"),
        (object(), r"^policy must be a LeRobot flow-matching policy .*got object$"),
        (tiny_dit(clip_dir, objective="diffusion"), r"^policy's objective must be 'flow_matching'"),
        (tiny_dit(clip_dir, integration_method="rk4"), r"integration_method must be 'euler'"),
        (tiny_dit(clip_dir, sigma_min=0.1), r"sigma_min must be 0"),
    ]:
        with pytest.raises(ValueError, match=match) as err:
            steer_flow(bad, None, cfg)
        assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="DiffusionPolicy"):  # and the reverse
        steer(policy, None, cfg)
    with pytest.raises(ValueError, match="strategy"):
        steer_flow(policy, NeverCalled(), GuidanceConfig(strategy="best_of_n"))
    with pytest.raises(ValueError, match="needs a scorer"):
        steer_flow(policy, None, GuidanceConfig(rule="ldmg", scale=1.0))
    with pytest.raises(ValueError, match="score_on"):
        steer_flow(policy, None, cfg, score_on="eps")
    with steer_flow(policy, None, cfg), pytest.raises(ValueError, match="already"):
        steer_flow(policy, None, cfg).attach()


def test_lerobots_own_processors_around_a_steered_flow_policy(policy):
    # the tiny CLIP directory also holds a tiny CLIPTokenizer, so LeRobot's own preprocessor
    # tokenises the task string offline; the scorer works in action units through LeRobot's
    # postprocessor (action_unnormalizer + ActionUnitsScorer)
    stats = {
        "observation.state": {"min": -torch.ones(STATE), "max": torch.ones(STATE)},
        "action": {"min": torch.tensor([-2.0, -1.0]), "max": torch.tensor([2.0, 3.0])},
    }
    pre, post = make_multi_task_dit_pre_post_processors(policy.config, dataset_stats=stats)
    target = torch.tensor([1.5, -0.5])  # action units

    def run(cfg=None, scorer=None, **kw):
        torch.manual_seed(2)
        policy.reset()
        st = None if cfg is None else steer_flow(policy, scorer, cfg, **kw)
        with st if st is not None else contextlib.nullcontext(), torch.inference_mode():
            acts = []
            for t in range(4):
                obs = {"observation.state": torch.full((STATE,), 0.1 * t), "task": "touch it"}
                acts.append(post(policy.select_action(pre(obs))))
        return torch.cat(acts)  # (4, Da): one chunk in action units

    base = run()
    assert torch.equal(run(GuidanceConfig(rule="none", repeats=1), NeverCalled()), base)
    unnormalize = action_unnormalizer(post)
    scorer = ActionUnitsScorer(end_scorer(target.tolist()), None)
    cfg = GuidanceConfig(rule="positive", scale=1.0, repeats=1)
    moved = run(cfg, scorer, unnormalize=unnormalize)
    assert (moved[-1] - target).norm() < (base[-1] - target).norm() - 0.05, (base, moved)
