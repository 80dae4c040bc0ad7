"""The baselines: best_of_n and itps (sampling strategies), dng (a posterior rule), and
the denoiser calls each spends per plan."""

import pytest
import torch
from toys import toy_logits, toy_model

from ldmg.benchmarks.cubetouch.evaluation.rollout import METHODS, EvalSettings, run_cell
from ldmg.guidance import RULES, apply_rule, dng, objective, rule_names
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.policy import DiffusionPolicy, PolicyConfig
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.scorers import ClassifierScorer, Scores

SHAPE = (16, 16, 2)


_model = toy_model


def _scorer():
    return ClassifierScorer(toy_logits(), 0, [1, 2, 3])


def _sample(cfg, seed=0, scorer=None, model=None):
    return GuidedDDIMSampler(guidance=cfg).sample(
        model or _model(),
        None,
        SHAPE,
        scorer=scorer,
        generator=torch.Generator().manual_seed(seed),
    )


# -- dng --------------------------------------------------------------------------------


def test_dng_formula_on_hand_made_tensors():
    f = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    dist = torch.tensor([[0.7, 1.6], [0.1, 3.0]])
    dist_grad = torch.tensor([[[1.0, 0.0], [0.0, 1.0]], [[2.0, 2.0], [-1.0, 4.0]]])
    posterior = torch.tensor([[0.5, 0.2], [0.75, 0.0]])
    # odds p / (1 - p): row 0: 1 and 0.25; row 1: 3 and 0.
    want = torch.tensor([[1.0 + 1.0, 2.0 + 0.25], [6.0, 6.0]])
    assert torch.allclose(dng(f, dist, dist_grad, posterior), want)
    assert torch.allclose(apply_rule("dng", f, dist, dist_grad, posterior=posterior), want)
    # A certain obstacle (p = 1) gives a huge but finite weight.
    g = dng(f, dist, dist_grad, torch.tensor([[1.0, 0.0], [0.0, 0.0]]))
    assert torch.isfinite(g).all() and g[0, 0] > 1e6


def test_dng_without_a_posterior_raises_clearly():
    f, dist, dist_grad = torch.zeros(2, 3), torch.ones(2, 2), torch.zeros(2, 2, 3)
    with pytest.raises(ValueError, match="posterior"):
        apply_rule("dng", f, dist, dist_grad)
    with pytest.raises(ValueError, match=r"posterior must be \(B, J\)"):
        dng(f, dist, dist_grad, torch.ones(2, 3))

    def no_posterior(x, k, cond):
        s = _scorer()(x, k, cond)
        return Scores(s.d_pos, s.f, s.dist, s.dist_grad)

    with pytest.raises(ValueError, match="needs the scorer's per-obstacle posterior"):
        _sample(GuidanceConfig(rule="dng", repeats=1), scorer=no_posterior)


def test_classifier_scorer_fills_the_softmax_posterior():
    x = torch.randn(5, 16, 2, generator=torch.Generator().manual_seed(2))
    scorer = _scorer()
    s = scorer(x, torch.zeros(5, dtype=torch.long), None)
    p = torch.softmax(scorer.classifier_fn(x, None, None), -1)[:, [1, 2, 3]]
    assert s.posterior.shape == (5, 3)
    assert torch.allclose(s.posterior, p) and torch.allclose(s.posterior, torch.exp(-s.dist))


def test_names_dng_is_a_posterior_rule_and_all_baselines_are_methods():
    assert "dng" not in rule_names() and "dng" not in RULES
    assert rule_names(with_posterior=True)[-1] == "dng"
    assert {"dng", "best_of_n", "itps"} <= set(METHODS)
    g = EvalSettings().guidance("dng")
    assert g.rule == "dng" and g.strategy == "rule" and g.scale == 1.0


# -- best_of_n ----------------------------------------------------------------------------


def test_best_of_n_keeps_the_best_of_the_same_n_draws():
    n, scorer = 6, _scorer()
    got = _sample(GuidanceConfig(strategy="best_of_n", n_samples=n, repeats=2), 4, scorer)
    gen = torch.Generator().manual_seed(4)
    plain = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=2))
    draws, scores = [], []
    for _ in range(n):
        x = plain.sample(_model(), None, SHAPE, generator=gen).actions
        s = scorer(x, torch.zeros(SHAPE[0], dtype=torch.long), None)
        draws.append(x)
        scores.append(objective(s.d_pos, s.dist))
    idx = torch.stack(scores).argmax(0)  # (B,)
    want = torch.stack(draws)[idx, torch.arange(SHAPE[0])]
    assert torch.equal(got.actions, want)
    assert len(set(idx.tolist())) > 1  # the rows really choose among the draws
    assert got.denoiser_calls == n * 10 * 2 and got.scorer_calls == n


def test_best_of_n_with_one_sample_is_the_unguided_sampler():
    one = _sample(GuidanceConfig(strategy="best_of_n", n_samples=1), 3, _scorer()).actions
    assert torch.equal(one, _sample(GuidanceConfig(rule="none"), 3).actions)


def test_best_of_n_needs_a_scorer_and_refuses_x_init():
    cfg = GuidanceConfig(strategy="best_of_n")
    with pytest.raises(ValueError, match=r"best_of_n .* needs a scorer"):
        _sample(cfg)
    with pytest.raises(ValueError, match="x_init"):
        GuidedDDIMSampler(guidance=cfg).sample(
            _model(), None, SHAPE, scorer=_scorer(), x_init=torch.zeros(SHAPE)
        )


# -- itps ---------------------------------------------------------------------------------


def test_itps_with_zero_steps_is_the_unguided_sampler():
    scorer = _scorer()
    cfg = GuidanceConfig(rule="additive", strategy="itps", mcmc_steps=0, repeats=3)
    out = _sample(cfg, 5, scorer)
    assert torch.equal(out.actions, _sample(GuidanceConfig(rule="none", repeats=3), 5).actions)
    assert out.scorer_calls == 0 and out.denoiser_calls == 30


def test_itps_steps_raise_the_objective():
    scorer = _scorer()
    k0 = torch.zeros(SHAPE[0], dtype=torch.long)

    def mean_d(cfg):
        x = _sample(cfg, 6, scorer).actions
        s = scorer(x, k0, None)
        return objective(s.d_pos, s.dist).mean().item()

    base = mean_d(GuidanceConfig(rule="none", repeats=1))
    steps = [
        mean_d(GuidanceConfig(rule="additive", strategy="itps", mcmc_steps=m, scale=2.0, repeats=1))
        for m in (1, 3)
    ]
    assert min(steps) > base + 0.2, (base, steps)


def test_itps_callback_and_diagnostics_mark_the_mcmc_calls():
    kinds = []
    cfg = GuidanceConfig(rule="additive", strategy="itps", mcmc_steps=2, repeats=1, start=0.5)
    out = GuidedDDIMSampler(guidance=cfg).sample(
        _model(),
        None,
        SHAPE,
        scorer=_scorer(),
        generator=torch.Generator().manual_seed(0),
        return_diagnostics=True,
        callback=lambda st: kinds.append((st.step, st.kind)),
    )
    assert len(kinds) == out.denoiser_calls == 10 + 5 * 2
    assert [s for s, kd in kinds if kd == "mcmc"] == [5, 5, 6, 6, 7, 7, 8, 8, 9, 9]
    assert len(out.diagnostics) == out.scorer_calls == 10
    assert {d.kind for d in out.diagnostics} == {"mcmc"}


# -- calls per plan, validation -----------------------------------------------------------


@pytest.mark.parametrize(
    ("method", "calls"),
    [
        ("none", 10 * 4),
        ("additive", 10 * 4),
        ("ldmg", 10 * 4),
        ("dng", 10 * 4),
        ("best_of_n", 10 * 10 * 4),
        ("itps", 10 * (4 + 3)),
    ],
)
def test_denoiser_calls_per_plan_of_every_method(method, calls):
    base, seen = _model(), []

    def model(x, k, cond):
        seen.append(x.shape[0])
        return base(x, k, cond)

    out = _sample(EvalSettings().guidance(method), 0, _scorer(), model)
    assert out.denoiser_calls == len(seen) == calls
    assert seen == [SHAPE[0]] * calls  # each call on the whole batch


def test_new_fields_are_validated_with_their_names_and_ranges():
    with pytest.raises(ValueError, match="strategy must be one of"):
        GuidanceConfig(strategy="beam")
    with pytest.raises(ValueError, match=r"n_samples must be in \[1, 100\]"):
        GuidanceConfig(n_samples=0)
    with pytest.raises(ValueError, match=r"mcmc_steps must be in \[0, 100\]"):
        GuidanceConfig(mcmc_steps=101)
    with pytest.raises(ValueError, match=r"n_samples must be in \[1, 100\]"):
        EvalSettings(n_samples=101)
    with pytest.raises(ValueError, match=r"mcmc_steps must be in \[0, 100\]"):
        EvalSettings(mcmc_steps=-1)
    g = EvalSettings(n_samples=5, mcmc_steps=2)
    assert g.guidance("best_of_n").n_samples == 5 and g.guidance("itps").mcmc_steps == 2
    assert g.guidance("itps").rule == "additive" and g.guidance("best_of_n").rule == "none"


def test_run_cell_reports_denoiser_calls_per_plan():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, n_layers=1)).eval()
    s = EvalSettings(horizon=8, substeps=1, n_samples=2, mcmc_steps=1)
    for method, calls in [("none", 10), ("dng", 10), ("best_of_n", 20), ("itps", 20)]:
        d = run_cell(policy, clf, "diagonal", method, 2, seed=0, settings=s, progress=False)
        assert d.extra["plans"] >= 1
        assert d.to_dict()["denoiser_calls_per_plan"] == calls, method
