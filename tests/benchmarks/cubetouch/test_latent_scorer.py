"""The latent scorer through its ``scorer_factory``, end to end: the distances and flows a
factory-built scorer returns match eqs. 1, 3, 4 computed by hand; it runs inside
``run_cell``; and ``ldmg cubes eval``'s latent arguments build it from checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
from ldmg.benchmarks.cubetouch.scorers.latent.conditions import ConditionSet, build_conditions
from ldmg.benchmarks.cubetouch.scorers.latent.encoder import EncoderConfig, ObservationEncoder
from ldmg.benchmarks.cubetouch.scorers.latent.io import save_latent_checkpoint
from ldmg.benchmarks.cubetouch.scorers.latent.options import ScorerOptions, build_scorer_factory
from ldmg.benchmarks.cubetouch.scorers.latent.scorer import LatentScorerFactory
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv, state_obs
from ldmg.benchmarks.cubetouch.sim.layouts import get_layout
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics
from ldmg.models.policy import DiffusionPolicy, PolicyConfig

F64 = torch.float64


class LinearDynamics(nn.Module):
    """z_hat_f = z_t + (f + 1) x A for frames f < F: known, differentiable, hand-checkable."""

    def __init__(self, a: torch.Tensor, frames: int = 1) -> None:
        super().__init__()
        self.a, self.n = a, frames

    def forward(self, z_t, x, k):
        step = x.flatten(1).to(self.a.dtype) @ self.a
        out = torch.stack([z_t + (f + 1) * step for f in range(self.n)], 1)
        return out[:, 0] if self.n == 1 else out


def _encoder(seed: int = 0) -> ObservationEncoder:
    g = torch.Generator().manual_seed(seed)
    enc = ObservationEncoder(EncoderConfig(phi="state", latent_dim=10))
    enc.latent_mean.copy_(torch.randn(10, generator=g) * 0.1)
    enc.latent_scale.fill_(1.7)
    return enc


def _phi(enc, agent, cubes) -> torch.Tensor:
    raw = torch.from_numpy(state_obs(np.asarray(agent), np.asarray(cubes))).double()
    return (raw - enc.latent_mean.double()) / float(enc.latent_scale)


def _hand_conditions() -> ConditionSet:
    """cube_blockade frames with arbitrary but fixed states: 2 blue, 1 red, 3 green, 1 yellow."""
    rng = np.random.default_rng(3)
    counts = {"blue": 2, "red": 1, "green": 3, "yellow": 1}
    states = {
        c: {
            "agent_pos": rng.uniform(40, 470, (n, 2)),
            "cube_pos": rng.uniform(40, 470, (n, 4, 2)),
            "cube_angle": rng.uniform(-3, 3, (n, 4)),
        }
        for c, n in counts.items()
    }
    return ConditionSet(get_layout("cube_blockade"), 1, 0, states)


def _start_states(n: int) -> list[dict]:
    out = []
    for i in range(n):
        env = CubeTouchEnv("state", "cube_blockade")
        env.reset(seed=100 + i)
        out.append(env.get_full_state())
    return out


def _soft(costs: list[torch.Tensor]) -> torch.Tensor:
    return torch.logsumexp(torch.stack(costs), 0)


@pytest.mark.parametrize(("metric", "frames"), [("squared", 1), ("l2", 2)])
def test_factory_scorer_matches_equations_by_hand(metric, frames):
    torch.set_default_dtype(F64)
    try:
        enc = _encoder().double()
        a = torch.randn(32, 10, generator=torch.Generator().manual_seed(1)) * 0.3
        dyn = LinearDynamics(a, frames)
        cs = _hand_conditions()
        sigma = 0.7
        factory = LatentScorerFactory(enc, dyn, [cs], sigma=sigma, metric=metric)
        layout = get_layout("cube_blockade")
        states = _start_states(2)
        scorer = factory(layout, states)
        x = torch.randn(2, 16, 2, generator=torch.Generator().manual_seed(2)) * 0.5
        s = scorer(x, torch.full((2,), 40), {"global_cond": torch.zeros(2, 3)})

        emb = {
            c: _phi(enc, cs.states[c]["agent_pos"], cs.states[c]["cube_pos"]) for c in CUBE_NAMES
        }
        for b in range(2):
            xb = x[b].flatten().clone().requires_grad_(True)
            z_t = _phi(enc, states[b]["agent_pos"][None], states[b]["cube_pos"][None])[0]
            z_hat = [z_t + (f + 1) * (xb @ a) for f in range(frames)]

            def cost(e, z):
                sq = ((e - z) ** 2).sum()
                return (sq if metric == "squared" else sq.sqrt()) / sigma

            # eq. 1's positive half / eq. 3's potential: log sum_i exp(-c(e+_i, z_hat))
            d_pos = _soft([-cost(e, z) for e in emb["blue"] for z in z_hat])
            # eq. 4, one avoid group per obstacle, in layout.avoid order (red, green, yellow)
            d_obs = [-_soft([-cost(e, z) for e in emb[c] for z in z_hat]) for c in layout.avoid]
            torch.testing.assert_close(s.d_pos[b], d_pos.detach())
            torch.testing.assert_close(s.dist[b], torch.stack(d_obs).detach())
            (f,) = torch.autograd.grad(d_pos, xb, retain_graph=True)  # eq. 3: f = grad d+
            torch.testing.assert_close(s.f[b], f)
            for j, dj in enumerate(d_obs):
                (gj,) = torch.autograd.grad(dj, xb, retain_graph=True)
                torch.testing.assert_close(s.dist_grad[b, j], gj)
            if metric == "squared" and frames == 1:
                # and eq. 3 in closed form: f = A sum_i w_i 2 (e_i - z_hat) / sigma
                zh = z_hat[0].detach()
                w = torch.softmax(torch.stack([-cost(e, zh) for e in emb["blue"]]), 0)
                g_z = sum(wi * 2 * (e - zh) / sigma for wi, e in zip(w, emb["blue"], strict=True))
                torch.testing.assert_close(s.f[b], a @ g_z)
    finally:
        torch.set_default_dtype(torch.float32)


def test_factory_goal_batch_check_and_lazy_conditions():
    enc = _encoder()
    dyn = LinearDynamics(torch.zeros(32, 10))
    cs = _hand_conditions()
    factory = LatentScorerFactory(enc, dyn, [cs], n_conditions=2, conditions_seed=4)
    states = _start_states(3)
    goal = get_layout("cube_blockade").with_goal("green", ["red"])
    scorer = factory(goal, states)
    torch.testing.assert_close(scorer.positives, cs.embed(enc)["green"])
    assert len(scorer.obstacles) == 1 and scorer.obstacles[0].shape == (1, 10)
    x, k = torch.zeros(3, 16, 2), torch.zeros(3, dtype=torch.long)
    with pytest.raises(ValueError, match="z_t has 3 rows"):
        scorer(x, k, {"global_cond": torch.zeros(2, 4)})
    # z_t follows the order of the states handed in
    flipped = factory(goal, states[::-1])
    s1, s2 = scorer(x, k, None), flipped(x, k, None)
    torch.testing.assert_close(s1.d_pos, s2.d_pos.flip(0))
    # a layout with no given conditions gets them built, deterministically
    diag = factory(get_layout("diagonal"), states)
    assert diag.positives.shape == (2, 10) and len(diag.obstacles) == 3
    built = build_conditions("diagonal", n=2, seed=4)
    torch.testing.assert_close(diag.positives, built.embed(enc)["blue"])
    info = factory.info
    assert info["conditions"]["cube_blockade"]["given"] is True
    assert info["conditions"]["diagonal"]["given"] is False and info["sigma"] == 0.1
    with pytest.raises(ValueError, match="sigma"):
        LatentScorerFactory(enc, dyn, sigma=0)


def _tiny_policy() -> DiffusionPolicy:
    torch.manual_seed(0)
    return DiffusionPolicy(PolicyConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16)).eval()


@pytest.fixture
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_run_cell_with_the_latent_factory(one_thread):
    enc = _encoder()
    torch.manual_seed(0)
    dyn = LatentDynamics(DynamicsConfig(latent_dim=10, n_frames=2, hidden_dim=16)).eval()
    factory = LatentScorerFactory(enc, dyn, [_hand_conditions()])
    seen = []

    def recording(layout, full_states):
        seen.append(len(full_states))
        return factory(layout, full_states)

    settings = EvalSettings(horizon=12, substeps=1, n_action_steps=4)
    res = run_cell(
        _tiny_policy(),
        None,
        "cube_blockade",
        "ldmg",
        runs=3,
        settings=settings,
        progress=False,
        collect_diagnostics=True,
        scorer_factory=recording,
    )
    assert seen[0] == 3 and all(n <= 3 for n in seen)
    assert len(seen) == res.diagnostics["replan"].max() + 1
    assert res.outcomes.shape == (3,) and res.diagnostics["cos_f_n"].shape[1] == 3
    assert np.isfinite(res.diagnostics["cos_f_n"]).all()


def _options(argv: list[str]) -> ScorerOptions:
    from ldmg.harness.cli import parse_typed

    return parse_typed(ScorerOptions, argv, "test")


def test_eval_arguments_build_the_factory_from_checkpoints(tmp_path):
    assert build_scorer_factory(_options([])) is None
    enc = _encoder()
    enc_dir = save_latent_checkpoint(
        tmp_path / "enc", enc, enc.config, {"standardizer": {"frames": 1, "scale": 1.7}}
    )
    from ldmg.models.io import file_sha256

    sha = file_sha256(enc_dir / "model.safetensors")
    dyn = LatentDynamics(DynamicsConfig(latent_dim=10, hidden_dim=8))
    dyn_dir = save_latent_checkpoint(
        tmp_path / "dyn", dyn, dyn.config, {"encoder": {"sha256": sha}}
    )
    cond = _hand_conditions().save(tmp_path / "c.json")
    args = ["--scorer", "latent", "--encoder", str(enc_dir), "--dynamics", str(dyn_dir)]
    args += ["--conditions", str(cond), "--sigma", "0.25", "--metric", "l2"]
    factory = build_scorer_factory(_options(args))
    assert factory.sigma == 0.25 and factory.metric == "l2" and len(factory.given) == 1
    scorer = factory(get_layout("cube_blockade"), _start_states(2))
    assert scorer.positives.shape == (2, 10)
    info = factory.info
    assert info["phi"] == "state" and info["variant"] == "endpoint"
    assert info["encoder"]["sha256"] == sha
    missing = [
        "--scorer",
        "latent",
        "--encoder",
        str(tmp_path / "none"),
        "--dynamics",
        str(dyn_dir),
    ]
    with pytest.raises(ValueError, match="no latent encoder checkpoint"):
        build_scorer_factory(_options(missing))
    with pytest.raises(ValueError, match="sigma"):
        _options([*args, "--sigma", "0"])
