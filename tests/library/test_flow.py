"""The guided flow sampler: plain Euler at s = 0 (both conventions), mode shares against the
closed form on a Gaussian mixture, the same rule output as DDIM, autograd under
inference_mode, config validation.

``python tests/library/test_flow.py`` prints the measurement that chose ``FlowConfig.score_on``'s
default (the table of ldmg.flow's docstring).
"""

from __future__ import annotations

import math

import pytest
import torch

from ldmg.flow import FlowConfig, GuidedFlowSampler, guidance_weight, nearest_timestep
from ldmg.guidance import rule_names
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler, guidance_direction
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import ClassifierScorer, Scores


def mlp_velocity(seed: int = 0):
    """v(x (B, 16, 2), t (B,), cond) from a fixed random MLP (no training)."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(33, 64), torch.nn.Mish(), torch.nn.Linear(64, 32))

    def model(x, t, cond):
        return net(torch.cat([x.flatten(1), t[:, None].to(x.dtype)], 1)).view_as(x)

    return model


def linear_classifier():
    torch.manual_seed(1)
    lin = torch.nn.Linear(32, 4)
    return lambda x, k, cond: lin(x.flatten(1)) + 0.01 * k[:, None].to(x.dtype)


def times(n: int, convention: str) -> list[float]:
    return [i / n if convention == "data_at_1" else 1.0 - i / n for i in range(n + 1)]


# -- (1) s = 0 is plain Euler (and Heun) bit for bit -----------------------------------------


def plain_euler(model, x, ts):
    for i in range(len(ts) - 1):
        t = torch.full((x.shape[0],), ts[i])
        x = x + (ts[i + 1] - ts[i]) * model(x, t, None)
    return x


def plain_heun(model, x, ts):
    for i in range(len(ts) - 1):
        dt = ts[i + 1] - ts[i]
        v1 = model(x, torch.full((x.shape[0],), ts[i]), None)
        x2 = x + dt * v1
        v2 = model(x2, torch.full((x.shape[0],), ts[i + 1]), None)
        x = x + (0.5 * dt) * (v1 + v2)
    return x


@pytest.mark.parametrize("convention", ["data_at_1", "data_at_0"])
@pytest.mark.parametrize("rule", ["none", "ldmg"])
def test_scale_zero_is_a_plain_euler_integration_bit_for_bit(convention, rule):
    model = mlp_velocity()
    x0 = torch.randn(5, 16, 2, generator=torch.Generator().manual_seed(3))
    flow = FlowConfig(num_steps=7, convention=convention)
    cfg = GuidanceConfig(rule=rule, scale=0.0, repeats=1)
    scorer = ClassifierScorer(linear_classifier(), 0, [1, 2, 3])
    with torch.no_grad():
        want = plain_euler(model, x0, times(7, convention))
    out = GuidedFlowSampler(flow, cfg).sample(model, None, x0.shape, scorer=scorer, x_init=x0)
    assert torch.equal(out.actions, want)
    assert out.denoiser_calls == 7 and out.scorer_calls == 0
    # and the default noise is torch.randn(shape) from the generator, as the DDIM sampler's
    gen_out = GuidedFlowSampler(flow).sample(
        model, None, x0.shape, generator=torch.Generator().manual_seed(3)
    )
    assert torch.equal(gen_out.actions, want)


@pytest.mark.parametrize("convention", ["data_at_1", "data_at_0"])
def test_heun_unguided_is_the_plain_heun_scheme(convention):
    model = mlp_velocity(1)
    x0 = torch.randn(4, 16, 2, generator=torch.Generator().manual_seed(0))
    out = GuidedFlowSampler(FlowConfig(num_steps=5, solver="heun", convention=convention)).sample(
        model, None, x0.shape, x_init=x0
    )
    with torch.no_grad():
        assert torch.equal(out.actions, plain_heun(model, x0, times(5, convention)))
    assert out.denoiser_calls == 10


@pytest.mark.parametrize("convention", ["data_at_1", "data_at_0"])
def test_a_given_time_grid_is_integrated_as_given(convention):
    # a policy's own float32 linspace grid (LeRobot's flow policies integrate on one): 96 of
    # the 101 points of linspace(0, 1, 101) differ from i / 100 as Python floats
    grid = torch.linspace(0, 1, 8, dtype=torch.float32).tolist()
    if convention == "data_at_0":
        grid = grid[::-1]
    assert grid != times(7, convention)
    model = mlp_velocity(2)
    x0 = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(4))
    flow = FlowConfig(num_steps=7, convention=convention)
    cfg = GuidanceConfig(rule="ldmg", scale=0.0, repeats=1)
    scorer = ClassifierScorer(linear_classifier(), 0, [1, 2, 3])
    sampler = GuidedFlowSampler(flow, cfg, times=grid)
    out = sampler.sample(model, None, x0.shape, scorer=scorer, x_init=x0)
    with torch.no_grad():
        assert torch.equal(out.actions, plain_euler(model, x0, grid))
    assert sampler.times == grid
    assert sampler.taus == (grid if convention == "data_at_1" else [1.0 - t for t in grid])
    with pytest.raises(ValueError, match="num_steps \\+ 1 = 8 entries"):
        GuidedFlowSampler(flow, times=grid[:-1])
    with pytest.raises(ValueError, match="noise to data"):
        GuidedFlowSampler(flow, times=grid[::-1])


# -- (2) mode shares against the closed form on a 2D Gaussian mixture ------------------------

MU = torch.tensor([[-1.5, 0.0], [1.5, 0.0]])
WEIGHTS = torch.tensor([0.5, 0.5])
SIGMA = 0.25


def mixture_velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """The exact marginal velocity E[x1 - x0 | x_tau = x] of the path x_tau = tau x1 +
    (1 - tau) x0, x1 ~ sum_i w_i N(mu_i, sigma^2 I), x0 ~ N(0, I); x (B, 2), tau (B,).

    Per component x_tau ~ N(tau mu_i, s^2 I), s^2 = tau^2 sigma^2 + (1 - tau)^2, and
    E[x1 - x0 | x_tau, i] = mu_i + (tau sigma^2 - (1 - tau)) / s^2 (x - tau mu_i); the
    posterior weights are w_i N(x; tau mu_i, s^2 I) normalised."""
    t = tau[:, None, None]
    s2 = t**2 * SIGMA**2 + (1 - t) ** 2  # (B, 1, 1)
    diff = x[:, None, :] - t * MU[None]  # (B, K, 2)
    logr = WEIGHTS.log()[None] - (diff**2).sum(-1) / (2 * s2[..., 0]) - s2[..., 0].log()
    r = torch.softmax(logr, dim=1)
    return (r[..., None] * (MU[None] + (t * SIGMA**2 - (1 - t)) / s2 * diff)).sum(1)


def mixture_model(convention: str):
    if convention == "data_at_1":
        return lambda x, t, cond: mixture_velocity(x.flatten(1), t).view_as(x)
    return lambda x, t, cond: -mixture_velocity(x.flatten(1), 1 - t).view_as(x)


class LinearScorer:
    """d+ = a . x (no obstacles), whatever the level: f = a."""

    def __init__(self, a: list[float]) -> None:
        self.a = torch.tensor(a)

    def __call__(self, x, k, cond):
        xf = x.flatten(1)
        a = self.a.to(xf)
        b, d = xf.shape
        return Scores(xf @ a, a.expand(b, d).clone(), xf.new_zeros(b, 0), xf.new_zeros(b, 0, d))


def closed_form_share(alpha: float, s: float = 1.0) -> float:
    """The right mode's share under exponential tilting p(x1) exp(s a . x1), a = (alpha, 0).

    Tilting component i, w_i N(mu_i, sigma^2 I) exp(s a . x1), integrates to
    w_i exp(s a . mu_i + s^2 sigma^2 |a|^2 / 2) and is N(mu_i + s sigma^2 a, sigma^2 I): the
    weights become w_i exp(s a . mu_i) (normalised), the means move by s sigma^2 a. The
    share of x > 0 is then sum_i w~_i Phi((mu_i,x + s sigma^2 alpha) / sigma)."""
    a = torch.tensor([alpha, 0.0], dtype=torch.float64)
    w = WEIGHTS.double() * torch.exp(s * MU.double() @ a)
    w = w / w.sum()
    shift = s * SIGMA**2 * alpha
    phi = [0.5 * (1 + math.erf((float(m) + shift) / SIGMA / math.sqrt(2))) for m in MU[:, 0]]
    return float(sum(float(wi) * p for wi, p in zip(w, phi, strict=True)))


def right_share(x: torch.Tensor) -> float:
    return (x.flatten(1)[:, 0] > 0).double().mean().item()


def mode_shift(alpha, score_on, steps, seed=0, n=4000, convention="data_at_1", solver="euler"):
    """(unguided share, guided share) of the right mode from the same initial noise."""
    model = mixture_model(convention)
    flow = FlowConfig(num_steps=steps, score_on=score_on, convention=convention, solver=solver)
    guided = GuidedFlowSampler(flow, GuidanceConfig(rule="positive", scale=1.0, repeats=1))
    plain = GuidedFlowSampler(flow)
    shape = (n, 1, 2)
    base = plain.sample(model, None, shape, generator=torch.Generator().manual_seed(seed))
    out = guided.sample(
        model, None, shape, LinearScorer([alpha, 0.0]), torch.Generator().manual_seed(seed)
    )
    return right_share(base.actions), right_share(out.actions)


def test_guidance_moves_the_mode_share_by_the_closed_form_amount():
    # alpha = 0.3: the closed form moves the right mode's share from 0.5 to 0.711 (+0.211).
    # Measured (seed 0, 4,000 samples, Euler N = 20): unguided 0.486, x1_hat guided 0.695
    # (+0.210); score_on="x" overshoots (0.824, +0.338); toward the left mode (alpha = -0.3,
    # pi0 convention) 0.290 (-0.196). Tolerance 0.03 on the shift (the paired draws share
    # their noise; the mean over seeds 0-3 was +0.195 at N = 10 and +0.205 at N = 50).
    want = closed_form_share(0.3) - 0.5
    assert abs(want - 0.211) < 1e-3
    base, got = mode_shift(0.3, "x1_hat", steps=20)
    assert abs(base - 0.5) < 0.03  # unguided: the mixture's own weights
    assert abs((got - base) - want) < 0.03, (base, got, want)
    assert abs(got - (want + 0.5)) < 0.04
    # the alternative the default was chosen against lands farther from the closed form
    base_x, got_x = mode_shift(0.3, "x", steps=20)
    assert base_x == base and abs((got_x - base) - want) > abs((got - base) - want) + 0.05
    # guidance away from the mode moves the share the other way by the mirrored amount
    base_neg, got_neg = mode_shift(-0.3, "x1_hat", steps=20, convention="data_at_0")
    assert abs((got_neg - base_neg) + want) < 0.03, (base_neg, got_neg)


# -- (3) the same Scores in gives the same direction in both samplers ------------------------


class ConstantScorer:
    """The same Scores whatever x and k: (B, D = 32) with J = 3 obstacles and a posterior."""

    def __init__(self, b: int) -> None:
        g = torch.Generator().manual_seed(11)
        self.scores = Scores(
            d_pos=torch.randn(b, generator=g),
            f=torch.randn(b, 32, generator=g),
            dist=torch.rand(b, 3, generator=g) + 0.1,
            dist_grad=torch.randn(b, 3, 32, generator=g),
            posterior=torch.rand(b, 3, generator=g) * 0.9,
        )

    def __call__(self, x, k, cond):
        return self.scores


@pytest.mark.parametrize("max_grad_norm", [None, 0.5])
def test_ddim_and_flow_samplers_turn_the_same_scores_into_the_same_direction(max_grad_norm):
    scorer = ConstantScorer(3)

    def zero_velocity(x, t, cond):  # x1_hat = x: the chain rule is the identity
        return torch.zeros_like(x)

    def eps_model(x, k, cond):
        return 0.1 * x

    for rule in rule_names(with_posterior=True):
        cfg = GuidanceConfig(rule=rule, scale=0.5, repeats=2, max_grad_norm=max_grad_norm)
        want = guidance_direction(cfg, scorer.scores)
        seen: dict[str, list] = {"ddim": [], "flow": []}
        GuidedDDIMSampler(guidance=cfg).sample(
            eps_model, None, (3, 16, 2), scorer, callback=seen["ddim"].append
        )
        GuidedFlowSampler(FlowConfig(num_steps=4, score_on="x1_hat"), cfg).sample(
            zero_velocity, None, (3, 16, 2), scorer, callback=seen["flow"].append
        )
        for name, states in seen.items():
            guided = [st for st in states if st.g is not None]
            assert guided, (rule, name)
            for st in guided:
                assert torch.equal(st.scores.f, scorer.scores.f), (rule, name)
                assert torch.equal(st.scores.dist_grad, scorer.scores.dist_grad), (rule, name)
                assert torch.equal(st.g, want), (rule, name)


def test_the_flow_velocity_takes_the_direction_with_the_stated_weight():
    scorer = ConstantScorer(2)
    cfg = GuidanceConfig(rule="ldmg", scale=0.7, repeats=1)
    g = guidance_direction(cfg, scorer.scores).reshape(2, 16, 2)
    for convention, sign in (("data_at_1", 1.0), ("data_at_0", -1.0)):
        states = []
        GuidedFlowSampler(FlowConfig(num_steps=4, score_on="x", convention=convention), cfg).sample(
            mlp_velocity(), None, (2, 16, 2), scorer, callback=states.append
        )
        assert [st.g is None for st in states] == [True, False, False, False]  # tau = 0: w = inf
        for i, st in enumerate(states[1:], start=1):
            tau = i / 4
            c = (tau**2 + (1 - tau) ** 2) ** 0.5  # the scorer saw x / c: f, dist_grad / c
            assert torch.equal(st.scores.f, scorer.scores.f / c)
            gi = st.g.reshape(2, 16, 2)
            want = st.eps + (sign * 0.7 * guidance_weight(tau)) * gi
            assert torch.equal(st.eps_hat, want)
            assert torch.equal(st.g, guidance_direction(cfg, st.scores))
            # LDMG is linear in f and reads only the normals' directions: g(S / c) = g(S) / c
            torch.testing.assert_close(gi, g / c)
            assert st.t == (tau if convention == "data_at_1" else 1 - tau)


# -- the scorer's level: nearest DDPM timestep in log-SNR, DDPM-scaled sample -----------------


def test_score_on_x_hands_the_classifier_its_training_parametrisation():
    abar = NoiseScheduleConfig().ddpm().alphas_cumprod
    assert nearest_timestep(0.0, abar) == len(abar) - 1 and nearest_timestep(1.0, abar) == 0
    ks = [nearest_timestep(i / 20, abar) for i in range(1, 20)]
    assert ks == sorted(ks, reverse=True) and len(set(ks)) > 10  # monotone, resolving
    for tau in (0.2, 0.5, 0.8):
        k = nearest_timestep(tau, abar)
        ab_tau = tau**2 / (tau**2 + (1 - tau) ** 2)
        snr = lambda a: math.log(a / (1 - a))  # noqa: E731
        others = [abs(snr(float(a)) - snr(ab_tau)) for a in abar]
        assert abs(snr(float(abar[k])) - snr(ab_tau)) == pytest.approx(min(others))
        # x_tau / c is the DDPM sample sqrt(abar) x1 + sqrt(1 - abar) x0 at that SNR
        x1, x0 = torch.randn(2, 1000, dtype=torch.float64)
        c = (tau**2 + (1 - tau) ** 2) ** 0.5
        torch.testing.assert_close(
            (tau * x1 + (1 - tau) * x0) / c, ab_tau**0.5 * x1 + (1 - ab_tau) ** 0.5 * x0
        )
    seen = []
    clf = linear_classifier()

    def spy(x, k, cond):
        seen.append((x.clone(), k.clone()))
        return clf(x, k, cond)

    cfg = GuidanceConfig(rule="additive", scale=1.0, repeats=1)
    states = []
    sampler = GuidedFlowSampler(FlowConfig(num_steps=4, score_on="x"), cfg)
    sampler.sample(
        mlp_velocity(),
        None,
        (2, 16, 2),
        ClassifierScorer(spy, 0, [1, 2, 3]),
        callback=states.append,
    )
    assert len(seen) == 3
    for (x, k), st in zip(seen, states[1:], strict=True):
        tau = st.t
        assert k.tolist() == [nearest_timestep(tau, abar)] * 2 == [st.k] * 2
        assert torch.equal(x, st.x / (tau**2 + (1 - tau) ** 2) ** 0.5)
    seen.clear()
    GuidedFlowSampler(FlowConfig(num_steps=4, score_on="x1_hat"), cfg).sample(
        mlp_velocity(), None, (2, 16, 2), ClassifierScorer(spy, 0, [1, 2, 3])
    )
    assert len(seen) == 3 and all(k.tolist() == [0, 0] for _, k in seen)  # the clean level


# -- (4) gradients under torch.inference_mode() ----------------------------------------------


@pytest.mark.parametrize("score_on", ["x1_hat", "x"])
@pytest.mark.parametrize("solver", ["euler", "heun"])
def test_guided_flow_under_inference_mode_matches_and_really_differentiates(score_on, solver):
    model = mlp_velocity()
    scorer = ClassifierScorer(linear_classifier(), 0, [1, 2, 3])
    cfg = GuidanceConfig(rule="ldmg", scale=0.5, repeats=2, repeat_mode="renoise")
    sampler = GuidedFlowSampler(FlowConfig(num_steps=5, score_on=score_on, solver=solver), cfg)
    cond = torch.randn(3, 4)

    def run(c):
        gen = torch.Generator().manual_seed(2)
        return sampler.sample(model, c, (3, 16, 2), scorer, gen, return_diagnostics=True)

    want = run(cond)
    with torch.inference_mode():
        cond_inf = cond.clone()  # an inference tensor in cond as well
        got = run(cond_inf)
    assert cond_inf.is_inference() and got.actions.is_inference()
    assert torch.equal(got.actions, want.actions)
    assert got.scorer_calls == want.scorer_calls > 0
    assert all(d.f_norm.gt(0).all() for d in got.diagnostics)  # real gradients came back
    unguided = GuidedFlowSampler(sampler.flow, GuidanceConfig(rule="none", repeats=2))
    base = unguided.sample(model, cond, (3, 16, 2), generator=torch.Generator().manual_seed(2))
    assert not torch.allclose(got.actions, base.actions)


# -- (5) validation, strategies, counts ------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_steps": 0}, "num_steps"),
        ({"num_steps": 10_001}, "num_steps"),
        ({"solver": "rk4"}, "solver"),
        ({"convention": "pi0"}, "convention"),
        ({"score_on": "eps"}, "score_on"),
    ],
)
def test_bad_flow_config_values_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FlowConfig(**kwargs)


def test_the_flow_sampler_is_part_of_the_public_api():
    import ldmg

    assert ldmg.GuidedFlowSampler is GuidedFlowSampler and ldmg.FlowConfig is FlowConfig
    assert "GuidedFlowSampler" in ldmg.__all__ and "FlowConfig" in ldmg.__all__


def test_the_flow_sampler_refuses_what_the_ddim_sampler_refuses():
    with pytest.raises(ValueError, match="scale"):
        GuidanceConfig(scale=-1.0)
    with pytest.raises(ValueError, match="needs a scorer"):
        GuidedFlowSampler(guidance=GuidanceConfig(rule="ldmg")).sample(
            mlp_velocity(), None, (1, 16, 2)
        )
    with pytest.raises(ValueError, match="x_init"):
        GuidedFlowSampler(guidance=GuidanceConfig(strategy="best_of_n")).sample(
            mlp_velocity(), None, (1, 16, 2), ConstantScorer(1), x_init=torch.zeros(1, 16, 2)
        )


def test_window_repeats_strategies_and_counts():
    model, scorer = mlp_velocity(), ClassifierScorer(linear_classifier(), 0, [1, 2, 3])
    flow = FlowConfig(num_steps=10)

    def sample(cfg, **kw):
        states = []
        out = GuidedFlowSampler(flow, cfg).sample(
            model, None, (3, 16, 2), scorer, torch.Generator().manual_seed(4),
            callback=states.append, return_diagnostics=True, **kw,
        )  # fmt: skip
        return out, states

    out, states = sample(GuidanceConfig(rule="ldmg", repeats=2, start=0.2, stop=0.5))
    assert out.denoiser_calls == len(states) == 20 and out.scorer_calls == 6
    assert sorted({st.step for st in states if st.g is not None}) == [2, 3, 4]
    assert len(out.diagnostics) == 6 and {d.kind for d in out.diagnostics} == {"flow"}
    none, _ = sample(GuidanceConfig(rule="none", repeats=2))
    itps0, _ = sample(GuidanceConfig(rule="additive", strategy="itps", mcmc_steps=0, repeats=2))
    assert torch.equal(itps0.actions, none.actions) and itps0.scorer_calls == 0
    itps, states = sample(GuidanceConfig(rule="additive", strategy="itps", mcmc_steps=2, repeats=1))
    assert itps.denoiser_calls == 10 + 9 * 2 and itps.scorer_calls == 18  # tau = 0: no MCMC
    assert [st.kind for st in states[:4]] == ["flow", "mcmc", "mcmc", "flow"]
    best1, _ = sample(GuidanceConfig(strategy="best_of_n", n_samples=1, repeats=2))
    assert torch.equal(best1.actions, none.actions) and best1.scorer_calls == 1
    best, _ = sample(GuidanceConfig(strategy="best_of_n", n_samples=3, repeats=1))
    assert best.denoiser_calls == 30 and best.scorer_calls == 3
    heun_cfg = GuidanceConfig(rule="positive", repeats=1)
    heun = GuidedFlowSampler(FlowConfig(num_steps=4, solver="heun"), heun_cfg).sample(
        model, None, (3, 16, 2), scorer
    )
    # Heun: two calls per step; the first stage at tau = 0 and the last second stage at
    # tau = 1 are unguided (w = inf, w = 0)
    assert heun.denoiser_calls == 8 and heun.scorer_calls == 6


def test_renoise_keeps_the_paths_marginal_level():
    # a sample of the data (x1 = 0) at tau' = 0.6, renoised to tau = 0.4, has the path's
    # marginal there: x_tau = (1 - tau) x0, variance 0.36
    from ldmg.flow import FlowProcess

    proc = FlowProcess(GuidedFlowSampler(FlowConfig(num_steps=5)))
    x = 0.4 * torch.randn(40_000, 1, generator=torch.Generator().manual_seed(0))  # tau' = 0.6
    xr = proc.renoise(x, 2, torch.Generator().manual_seed(1))  # from tau_3 = 0.6 to tau_2
    assert abs(xr.var().item() - 0.36) < 0.01


if __name__ == "__main__":  # the measurement behind score_on's default (ldmg.flow)
    torch.set_num_threads(1)
    print("solver N alpha | closed-form shift | mean shift over seeds 0-3: x1_hat, x")
    for solver in ("euler", "heun"):
        for steps in (10, 50):
            for alpha in (0.1, 0.3, 0.6):
                shifts = {}
                for score_on in ("x1_hat", "x"):
                    pairs = [mode_shift(alpha, score_on, steps, s, solver=solver) for s in range(4)]
                    shifts[score_on] = sum(g - b for b, g in pairs) / len(pairs)
                print(
                    f"{solver} {steps} {alpha} | {closed_form_share(alpha) - 0.5:.3f} | "
                    f"{shifts['x1_hat']:.3f}, {shifts['x']:.3f}"
                )
