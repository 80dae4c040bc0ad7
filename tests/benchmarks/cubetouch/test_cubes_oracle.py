"""The oracle scorer: its simulation is the pymunk env's, its square distance is the brute
force one, its gradients are the finite differences of its values (float64), and it runs
inside the guided sampler with every rule and inside ``run_cell``."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch.data.expert import box_distance
from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, run_cell
from ldmg.benchmarks.cubetouch.scorers.oracle import (
    OracleConfig,
    OracleScorer,
    OracleScorerFactory,
    path_jacobian,
    simulate_path,
    square_sdf,
)
from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS, CUBE_SIZE, px_to_action
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
from ldmg.guidance import RULES
from ldmg.models.policy import DiffusionPolicy, PolicyConfig
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import batched_gradients

F64 = torch.float64
CORNER_CUBES = np.array([[60.0, 60.0], [452.0, 60.0], [60.0, 452.0], [452.0, 452.0]])


def test_path_equals_the_pymunk_env():
    rng = np.random.default_rng(0)
    env = CubeTouchEnv("state")
    env.fast_free_flight = False  # pymunk's own kinematic integration, substep by substep
    env.reset(
        options={
            "state": {
                "agent_pos": np.array([256.0, 240.0]),
                "cube_pos": CORNER_CUBES,
                "cube_angle": rng.uniform(-np.pi, np.pi, 4),
            }
        }
    )
    for segment in range(3):  # later segments start with the velocity the last one left
        start = env.get_full_state()
        centre = px_to_action(start["agent_pos"])
        acts = centre + rng.uniform(-0.25, 0.25, (14, 2))  # targets up to 64 px off: saturates
        acts[::5] = rng.uniform(-0.4, 0.4, (3, 2))  # and a few far jumps
        acts = acts.astype(np.float32)  # what run_cell hands the env
        visited = []
        for a in acts:
            _, _, term, _, info = env.step(a)
            assert not term and info["touched"] is None
            visited.append(env.get_full_state()["agent_pos"])
        path = simulate_path(
            torch.tensor(start["agent_pos"])[None],
            torch.tensor(start["agent_vel"])[None],
            torch.tensor(acts, dtype=F64)[None],
        )
        assert path.shape == (1, 14 * 10, 2)
        err = np.abs(path[0, 9::10].numpy() - np.array(visited)).max()
        assert err < 1e-9, (segment, err)
    assert np.abs(start["agent_vel"]).max() > 10  # the velocity was really carried over


def test_square_sdf_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([[[100.0, 120.0], [300.0, 250.0]]], dtype=F64)
    angle = torch.tensor([[0.4, -2.3]], dtype=F64)
    pts = centre[:, :1] + (torch.rand(1, 300, 2, generator=g, dtype=F64) - 0.5) * 120
    pts = torch.cat(
        [pts, centre[:, 1:] + (torch.rand(1, 300, 2, generator=g, dtype=F64) - 0.5) * 60], 1
    )
    sdf = square_sdf(pts, centre, angle)
    h = CUBE_SIZE / 2
    s = np.linspace(-h, h, 2001)
    edge = np.concatenate(
        [np.stack([s, np.full_like(s, v)], 1) for v in (-h, h)]
        + [np.stack([np.full_like(s, v), s], 1) for v in (-h, h)]
    )
    p = pts[0].numpy()
    for c in range(2):
        cx, cy = centre[0, c].numpy()
        a = angle[0, c].item()
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])  # local -> world
        boundary = edge @ rot.T + [cx, cy]
        dist = np.linalg.norm(p[:, None] - boundary[None], axis=-1).min(1)
        local = (p - [cx, cy]) @ rot  # world -> local
        inside = (np.abs(local) <= h).all(1)
        brute = np.where(inside, -dist, dist)
        assert inside.any() and (~inside).any()
        np.testing.assert_allclose(sdf[0, :, c].numpy(), brute, atol=1e-2)
    ref = box_distance(p, centre[0].numpy(), angle[0].numpy())
    np.testing.assert_allclose(sdf[0].numpy(), ref, atol=1e-9)


def _scene(b: int = 2):
    """Agent in the middle with some velocity, the four cubes around it (B copies, jittered)."""
    g = torch.Generator().manual_seed(1)
    agent = (
        torch.tensor([256.0, 256.0], dtype=F64).expand(b, 2)
        + torch.randn(b, 2, generator=g, dtype=F64) * 5
    )
    vel = torch.tensor([40.0, -25.0], dtype=F64).expand(b, 2).clone()
    cubes = torch.tensor(
        [[380.0, 260.0], [256.0, 160.0], [160.0, 300.0], [300.0, 380.0]], dtype=F64
    )
    cubes = cubes.expand(b, 4, 2) + torch.randn(b, 4, 2, generator=g, dtype=F64) * 5
    angle = torch.rand(b, 4, generator=g, dtype=F64) * 3.0
    return agent, vel, cubes, angle


def _toy_denoiser(d: int):
    w = torch.randn(d, d, generator=torch.Generator().manual_seed(2), dtype=F64) / d**0.5

    def denoise(x, k, cond):
        z = x.flatten(1) @ w.to(x.dtype) + 0.01 * k[:, None].to(x.dtype)
        return torch.tanh(z).view_as(x)

    return denoise


ALPHAS = NoiseScheduleConfig().ddpm().alphas_cumprod.to(F64)


def _chunk(agent, b=2, t=16):
    g = torch.Generator().manual_seed(3)
    steps = torch.randn(b, t, 2, generator=g, dtype=F64) * 0.06
    return (
        px_to_action(agent)[:, None]
        + torch.tensor([0.05, 0.02], dtype=F64) * torch.arange(1, t + 1, dtype=F64)[None, :, None]
        + steps.cumsum(1)
    )


@pytest.mark.parametrize("variant", ["path", "endpoint"])
@pytest.mark.parametrize(
    ("chunk", "eps_grad"), [("direct", False), ("x0_hat", False), ("x0_hat", True)]
)
@pytest.mark.parametrize("clip", ["hard", "smooth"])
def test_gradients_match_finite_differences(variant, chunk, eps_grad, clip):
    agent, vel, cubes, angle = _scene()
    cfg = OracleConfig(variant=variant, temperature=15.0, chunk=chunk, eps_grad=eps_grad, clip=clip)
    sc = OracleScorer(agent, vel, cubes, angle, 0, [1, 2, 3], 6, cfg, _toy_denoiser(32), ALPHAS)
    k = torch.tensor([30, 60])
    x = _chunk(agent)
    s = sc(x, k, None)
    assert s.f.shape == (2, 32) and s.dist_grad.shape == (2, 3, 32) and s.dist.shape == (2, 3)
    jac = torch.cat([s.f[:, None], s.dist_grad], 1)  # (B, 4, D)
    if chunk == "x0_hat" and not eps_grad:  # the reference holds eps(x) fixed too
        abar = ALPHAS[k][:, None, None]
        eps = sc.denoiser(x, k, None)

        def clean(y):
            return (y - (1 - abar).sqrt() * eps) / abar.sqrt()
    else:

        def clean(y):
            return sc.clean_estimate(y, k, None)

    h = 1e-6
    fd = torch.zeros_like(jac)
    flat = x.flatten(1)
    for i in range(32):
        e = torch.zeros_like(flat)
        e[:, i] = h
        up = sc.distances(clean((flat + e).view_as(x)))
        dn = sc.distances(clean((flat - e).view_as(x)))
        fd[:, :, i] = (up - dn) / (2 * h)
    scale = jac.abs().amax(-1, keepdim=True).clamp_min(1e-3)
    assert ((jac - fd).abs() / scale).max() < 1e-5
    assert jac.abs().amax() > 0.1  # the gradients are not trivially zero
    if chunk == "direct":  # entries after n_action_steps are not executed
        assert torch.equal(jac.view(2, 4, 16, 2)[:, :, 6:], torch.zeros(2, 4, 10, 2, dtype=F64))


def test_straight_through_is_exact_forward_and_nonvanishing():
    agent, vel, cubes, angle = _scene()
    k = torch.tensor([0, 0])
    far = px_to_action(agent)[:, None] + torch.tensor([0.8, 0.8], dtype=F64).expand(2, 16, 2)
    near = px_to_action(agent)[:, None] + 0.003 * torch.arange(16, dtype=F64)[None, :, None]
    near = near.expand(2, 16, 2)

    def scores(clip, x, n):
        cfg = OracleConfig(chunk="direct", clip=clip)
        return OracleScorer(agent, vel * 0, cubes, angle, 0, [1, 2, 3], n, cfg)(x, k, None)

    # Far targets saturate the clamp at every substep of 2 steps: the true gradient is zero.
    hard, st = scores("hard", far, 2), scores("straight_through", far, 2)
    assert torch.equal(hard.d_pos, st.d_pos) and torch.equal(hard.dist, st.dist)
    assert hard.f.abs().max() == 0 and st.f.abs().max() > 1.0
    # Where nothing saturates, straight-through is the true gradient.
    hard, st = scores("hard", near, 8), scores("straight_through", near, 8)
    torch.testing.assert_close(st.f, hard.f, rtol=1e-12, atol=0)
    torch.testing.assert_close(st.dist_grad, hard.dist_grad, rtol=1e-12, atol=0)


@pytest.mark.parametrize("variant", ["path", "endpoint"])
@pytest.mark.parametrize("chunk", ["direct", "x0_hat"])
def test_linear_gradient_equals_autograd_through_the_substeps(variant, chunk):
    """The straight-through fast path (simulate without autograd, chain through the PD law's
    constant Jacobian) gives autograd's float32 gradients bit for bit, saturation included."""
    g = torch.Generator().manual_seed(5)
    b = 64
    agent = torch.rand(b, 2, generator=g) * 400 + 50
    vel = torch.randn(b, 2, generator=g) * 300  # starts fast: the acceleration clamp saturates
    cubes = torch.rand(b, 4, 2, generator=g) * 400 + 50
    angle = torch.rand(b, 4, generator=g) * 3
    cfg = OracleConfig(variant=variant, chunk=chunk)
    sc = OracleScorer(agent, vel, cubes, angle, 0, [1, 2, 3], 14, cfg, _toy_denoiser(32), ALPHAS)
    assert sc.linear_gradient
    x = torch.randn(b, 16, 2, generator=g) * 0.9  # beyond [-1, 1] too: the box clamp saturates
    k = torch.randint(0, 100, (b,), generator=g)
    s = sc(x, k, None)
    xx = x.detach().requires_grad_(True)
    values = sc.distances(sc.clean_estimate(xx, k, None))
    ref = batched_gradients(values, xx)
    assert torch.equal(s.d_pos, values[:, 0].detach().float())
    assert torch.equal(s.dist, values[:, 1:].detach().float())
    assert torch.equal(s.f, ref[:, 0].float()) and torch.equal(s.dist_grad, ref[:, 1:].float())
    assert s.f.abs().amax() > 0.1
    hard_cfg = OracleConfig(chunk="direct", clip="hard")
    hard = OracleScorer(agent, vel, cubes, angle, 0, [1], 14, hard_cfg)
    assert not hard.linear_gradient


def test_path_jacobian_is_the_linear_response():
    n = 5
    jac = path_jacobian(n)
    assert jac.shape == (n * 10, n)
    assert torch.equal(jac[:10, 1:], torch.zeros(10, n - 1, dtype=F64))  # causal
    a = torch.randn(1, n, 2, dtype=F64) * 1e-3  # tiny targets around the start: no clamp
    start = torch.tensor([[256.0, 256.0]], dtype=F64)
    a0 = px_to_action(start)[:, None].expand(1, n, 2)
    moved = simulate_path(start, torch.zeros(1, 2, dtype=F64), a0 + a)
    rest = simulate_path(start, torch.zeros(1, 2, dtype=F64), a0)
    linear = torch.einsum("nt,btd->bnd", jac, a)
    torch.testing.assert_close(moved - rest, linear, rtol=1e-9, atol=1e-9)


def test_signs_follow_the_latent_scorer():
    agent, vel, cubes, angle = _scene(b=1)
    cfg = OracleConfig(variant="endpoint", chunk="direct", temperature=10.0)
    sc = OracleScorer(agent, vel * 0, cubes, angle, 0, [1], 14, cfg)
    to_blue = px_to_action(cubes[:, 0])[:, None].expand(1, 16, 2)
    to_red = px_to_action(cubes[:, 1])[:, None].expand(1, 16, 2)
    at_blue, at_red = sc(to_blue, torch.tensor([0]), None), sc(to_red, torch.tensor([0]), None)
    assert at_blue.d_pos > at_red.d_pos  # d+ larger = closer to the target
    assert at_red.dist[0, 0] < 0.1 < at_blue.dist[0, 0]  # d_j small near obstacle j
    end = sc.path(to_red)[0, -1]
    sdf = square_sdf(end[None, None], cubes[:, 1:2], angle[:, 1:2])[0, 0, 0] - AGENT_RADIUS
    torch.testing.assert_close(at_red.dist[0, 0], sdf / 10.0)
    # dist_grad points away from the obstacle: stepping along it increases d_j.
    x2 = to_red + 1e-3 * at_red.dist_grad[:, 0].view(1, 16, 2) / at_red.dist_grad.norm()
    assert sc(x2, torch.tensor([0]), None).dist[0, 0] > at_red.dist[0, 0]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"variant": "mid"}, "variant"),
        ({"temperature": 0.0}, "temperature"),
        ({"temperature": 2000.0}, "temperature"),
        ({"chunk": "x0"}, "chunk"),
        ({"eps_grad": 1}, "eps_grad"),
        ({"clip": "soft"}, "clip"),
        ({"n_action_steps": 0}, "n_action_steps"),
        ({"n_action_steps": 65}, "n_action_steps"),
    ],
)
def test_bad_config_raises_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        OracleConfig(**kwargs)


def _tiny_policy():
    torch.manual_seed(0)
    return DiffusionPolicy(PolicyConfig(down_dims=(16, 32), step_embed_dim=8)).eval()


def _start_states(layout: str, n: int):
    envs = [CubeTouchEnv("state", layout) for _ in range(n)]
    obs = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
    return [e.get_full_state() for e in envs], torch.tensor(
        np.stack([np.stack([o, o]) for o in obs])
    )


@pytest.mark.parametrize("rule", RULES)
def test_runs_inside_the_sampler_with_every_rule(rule):
    policy = _tiny_policy()
    states, obs = _start_states("diagonal", 3)
    scorer = OracleScorerFactory(policy)("diagonal", states)
    schedule = NoiseScheduleConfig(num_inference_steps=3)
    sampler = GuidedDDIMSampler(schedule, GuidanceConfig(rule=rule, repeats=1))
    out = policy.predict_action(obs, sampler, scorer, torch.Generator().manual_seed(0))
    base = policy.predict_action(
        obs, GuidedDDIMSampler(schedule), None, torch.Generator().manual_seed(0)
    )
    assert out["action_pred"].shape == (3, 16, 2) and torch.isfinite(out["action_pred"]).all()
    if rule != "none":
        assert not torch.allclose(out["action_pred"], base["action_pred"])


def test_factory_in_run_cell():
    policy = _tiny_policy()
    factory = OracleScorerFactory(policy, OracleConfig(variant="endpoint"))
    settings = EvalSettings(substeps=1, horizon=6)
    res = run_cell(
        policy, None, "cube_blockade", "ldmg", 2, 0, settings, False, scorer_factory=factory
    )
    assert res.runs == 2 and (res.steps > 0).all()
    assert factory.info == {**factory.config.to_dict(), "kind": "oracle", "n_action_steps": 14}
    assert factory.config.n_action_steps is None  # resolved from the policy
    with pytest.raises(ValueError, match="x0_hat"):
        OracleScorerFactory(None)
    with pytest.raises(ValueError, match="n_action_steps"):
        OracleScorerFactory(None, OracleConfig(chunk="direct"))


@pytest.mark.parametrize("strategy", ["rule", "itps"])
def test_the_samplers_eps_replaces_the_oracles_own_denoiser_call(strategy):
    """x0_hat with eps detached reads the eps the sampler has just computed at the same
    (x, k, cond): the same samples, bit for bit, with half the denoiser calls."""
    policy = _tiny_policy()
    states, obs = _start_states("diagonal", 3)
    scorer = OracleScorerFactory(policy)("diagonal", states)
    assert scorer.takes_eps
    calls = []
    plain = policy.denoise

    def counted(x, k, cond):
        calls.append(1)
        return plain(x, k, cond)

    policy.denoise = counted  # the sampler's model and the oracle's denoiser
    scorer.denoiser = counted
    schedule = NoiseScheduleConfig(num_inference_steps=3)
    sampler = GuidedDDIMSampler(schedule, GuidanceConfig(rule="ldmg", strategy=strategy))
    shared = policy.predict_action(obs, sampler, scorer, torch.Generator().manual_seed(0))
    n_shared = len(calls)
    calls.clear()

    class OwnCall:  # the same scorer, without takes_eps: it calls the denoiser itself
        def __call__(self, x, k, cond):
            return scorer(x, k, cond)

    own = policy.predict_action(obs, sampler, OwnCall(), torch.Generator().manual_seed(0))
    assert torch.equal(shared["action_pred"], own["action_pred"])
    assert n_shared == shared["denoiser_calls"]  # no call beyond the sampler's own
    if strategy == "rule":  # every call is scored: the oracle's own calls double them
        assert len(calls) == 2 * n_shared
    else:  # itps scores only its MCMC steps
        assert n_shared < len(calls) < 2 * n_shared
