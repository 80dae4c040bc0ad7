"""The guided DDIM sampler: exact equivalence to diffusers at s = 0, repeats, guidance."""

import itertools

import pytest
import torch
from toys import toy_logits, toy_model

from ldmg.guidance import RULES
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import ClassifierScorer

_model = toy_model
_classifier = toy_logits


def _plain_ddim(model, x):
    sched = NoiseScheduleConfig().ddim()
    for t in sched.timesteps:
        k = torch.full((x.shape[0],), int(t), dtype=torch.long)
        with torch.no_grad():
            x = sched.step(model(x, k, None), t, x).prev_sample
    return x


def test_timesteps_are_the_reference_ones():
    assert GuidedDDIMSampler().timesteps == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


@pytest.mark.parametrize("rule", RULES)
def test_scale_zero_equals_plain_diffusers_ddim_exactly(rule):
    model = _model()
    x0 = torch.randn(6, 16, 2, generator=torch.Generator().manual_seed(3))
    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=0.0, repeats=1))
    scorer = ClassifierScorer(_classifier(), 0, [1, 2, 3])
    out = sampler.sample(model, None, x0.shape, scorer=scorer, x_init=x0).actions
    assert torch.equal(out, _plain_ddim(model, x0))


def test_default_sampler_is_unguided_and_needs_no_scorer():
    model = _model()
    x0 = torch.randn(2, 16, 2)
    assert torch.equal(
        GuidedDDIMSampler().sample(model, None, x0.shape, x_init=x0).actions, _plain_ddim(model, x0)
    )


def test_same_k_repeats_shift_the_distribution_even_unguided():
    model = _model()
    x0 = torch.randn(4, 16, 2, generator=torch.Generator().manual_seed(0))
    one = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=1))
    four = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=4))
    assert not torch.allclose(
        one.sample(model, None, x0.shape, x_init=x0).actions,
        four.sample(model, None, x0.shape, x_init=x0).actions,
    )


def test_model_is_called_m_times_per_step_and_gradients_are_off_for_it():
    grad_flags = []
    base = _model()

    def model(x, k, cond):
        grad_flags.append(torch.is_grad_enabled())
        return base(x, k, cond)

    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule="ldmg", repeats=3))
    sampler.sample(model, None, (2, 16, 2), scorer=ClassifierScorer(_classifier(), 0, [1, 2, 3]))
    assert len(grad_flags) == 30 and not any(grad_flags)


def test_renoise_mode_is_seeded_and_differs_from_same_k():
    model = _model()
    scorer = ClassifierScorer(_classifier(), 0, [1, 2, 3])
    outs = []
    for mode in ["renoise", "renoise", "same_k"]:
        s = GuidedDDIMSampler(guidance=GuidanceConfig(rule="additive", repeat_mode=mode))
        outs.append(
            s.sample(
                model, None, (3, 16, 2), scorer=scorer, generator=torch.Generator().manual_seed(5)
            ).actions
        )
    assert torch.equal(outs[0], outs[1])
    assert not torch.allclose(outs[0], outs[2])


def test_renoise_keeps_the_marginal_noise_level():
    # An oracle denoiser for data = 0: eps = x / sqrt(1 - abar). Renoising a clean
    # estimate back to level k must give variance 1 - abar_k.
    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeat_mode="renoise"))
    x = torch.zeros(20000, 1)
    xk = sampler.renoise(x, 50, torch.Generator().manual_seed(0))
    ratio = sampler.alpha_bar(50) / sampler.alpha_bar(40)
    assert abs(xk.var().item() - (1 - ratio)) < 0.02


def test_guidance_raises_target_probability():
    model, clf = _model(), _classifier()
    scorer = ClassifierScorer(clf, 0, [1, 2, 3])
    p = {}
    for rule in ["none", "positive", "additive", "ldmg"]:
        s = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=3.0, repeats=2))
        x = s.sample(
            model, None, (256, 16, 2), scorer=scorer, generator=torch.Generator().manual_seed(0)
        ).actions
        p[rule] = torch.softmax(clf(x, None, None), -1)[:, 0].mean().item()
    assert p["positive"] > p["none"] + 0.05
    assert p["ldmg"] > p["none"] + 0.05
    assert p["additive"] > p["none"]


def test_diagnostics_per_denoiser_call():
    scorer = ClassifierScorer(_classifier(), 0, [1, 2, 3])
    s = GuidedDDIMSampler(guidance=GuidanceConfig(rule="additive", repeats=2))
    diags = s.sample(_model(), None, (5, 16, 2), scorer=scorer, return_diagnostics=True).diagnostics
    assert len(diags) == 20 and diags[0].k == 90 and diags[1].repeat == 1
    d = diags[3]
    assert d.f_norm.shape == (5,) and d.cos_f_n.shape == (5, 3) and d.dist.shape == (5, 3)
    assert ((d.cos_f_fneg >= -1 - 1e-5) & (d.cos_f_fneg <= 1 + 1e-5)).all()
    # Under log-sum-exp with one softmax, f- is parallel to f (the identity).
    torch.testing.assert_close(d.cos_f_fneg, torch.ones(5), atol=1e-4, rtol=0)


def test_guided_without_scorer_fails_clearly():
    with pytest.raises(ValueError, match="needs a scorer"):
        GuidedDDIMSampler(guidance=GuidanceConfig(rule="ldmg")).sample(_model(), None, (1, 16, 2))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"rule": "sum"}, "rule"),
        ({"scale": -1.0}, "scale"),
        ({"scale": float("nan")}, "scale"),
        ({"repeats": 0}, "repeats"),
        ({"repeat_mode": "loop"}, "repeat_mode"),
        ({"negatives": "max"}, "negatives"),
        ({"rho": 0.0}, "rho"),
    ],
)
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        GuidanceConfig(**kwargs)


def test_schedule_validation_names_the_field():
    with pytest.raises(ValueError, match="num_inference_steps"):
        NoiseScheduleConfig(num_inference_steps=0)
    with pytest.raises(ValueError, match="beta_schedule"):
        NoiseScheduleConfig(beta_schedule="cosine")


def _guided(rule="ldmg", **kw):
    return GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=2.0, repeats=2, **kw))


def test_callback_sees_every_call_and_can_replace_the_sample():
    model, scorer = _model(), ClassifierScorer(_classifier(), 0, [1, 2, 3])
    x0 = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(1))
    seen = []
    out = _guided().sample(
        model, None, x0.shape, scorer=scorer, x_init=x0, callback=lambda st: seen.append(st)
    )
    assert [st.call for st in seen] == list(range(20))
    assert [st.k for st in seen[:4]] == [90, 90, 80, 80] and seen[3].repeat == 1
    assert torch.equal(seen[-1].x_next, out.actions)
    assert all(torch.equal(a.x_next, b.x) for a, b in itertools.pairwise(seen))
    assert seen[0].g.shape == (3, 32) and seen[0].scores is not None
    # A callback's return value replaces x_next: zeroing after the last call gives zeros.
    last = len(seen) - 1
    out = _guided().sample(
        model,
        None,
        x0.shape,
        scorer=scorer,
        x_init=x0,
        callback=lambda st: torch.zeros_like(st.x_next) if st.call == last else None,
    )
    assert torch.equal(out.actions, torch.zeros_like(x0))


def test_guidance_window_guides_only_its_steps_and_the_full_window_is_the_default():
    model, scorer = _model(), ClassifierScorer(_classifier(), 0, [1, 2, 3])
    x0 = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(2))
    guided = []
    _guided(start=0.2, stop=0.5).sample(
        model, None, x0.shape, scorer=scorer, x_init=x0, callback=lambda st: guided.append(st)
    )
    assert sorted({st.k for st in guided if st.g is not None}) == [50, 60, 70]
    full = _guided().sample(model, None, x0.shape, scorer=scorer, x_init=x0).actions
    same = _guided(start=0.0, stop=1.0).sample(model, None, x0.shape, scorer=scorer, x_init=x0)
    assert torch.equal(full, same.actions)
    # A window that holds no step (int(9.5) = int(9.9) = 9) equals the unguided repeats.
    none = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=2))
    late = _guided(start=0.95, stop=0.99).sample(model, None, x0.shape, scorer=scorer, x_init=x0)
    assert torch.equal(late.actions, none.sample(model, None, x0.shape, x_init=x0).actions)


def test_max_grad_norm_clips_each_samples_guidance():
    model, scorer = _model(), ClassifierScorer(_classifier(), 0, [1, 2, 3])
    norms, raw = [], []
    _guided(max_grad_norm=1e-3).sample(
        model, None, (4, 16, 2), scorer=scorer, callback=lambda st: norms.append(st.g.norm(dim=-1))
    )
    _guided().sample(
        model, None, (4, 16, 2), scorer=scorer, callback=lambda st: raw.append(st.g.norm(dim=-1))
    )
    assert max(n.max().item() for n in norms) <= 1e-3 * (1 + 1e-5)
    assert max(n.max().item() for n in raw) > 1e-3  # the clip did something


def test_end_k_returns_the_sample_entering_that_level():
    model = _model()
    x0 = torch.randn(2, 16, 2, generator=torch.Generator().manual_seed(4))
    s = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=2))
    seen = []
    s.sample(model, None, x0.shape, x_init=x0, callback=lambda st: seen.append(st))
    part = s.sample(model, None, x0.shape, x_init=x0, end_k=60).actions
    first_at_60 = next(st for st in seen if st.k == 60)
    assert torch.equal(part, first_at_60.x)
    with pytest.raises(ValueError, match="end_k"):
        s.sample(model, None, x0.shape, x_init=x0, end_k=55)


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"start": 0.5, "stop": 0.5}, "start, stop"),
        ({"stop": 1.5}, "start, stop"),
        ({"max_grad_norm": 0.0}, "max_grad_norm"),
        ({"rule": "nope"}, "rule"),
    ],
)
def test_new_config_fields_are_validated(kw, field):
    with pytest.raises(ValueError, match=field):
        GuidanceConfig(**kw)


def test_strategies_are_objects_that_share_one_level_loop():
    from ldmg.sampler import BestOfNStrategy, ITPSStrategy, RuleStrategy

    kinds = {"rule": RuleStrategy, "itps": ITPSStrategy, "best_of_n": BestOfNStrategy}
    for name, cls in kinds.items():
        strategy = GuidanceConfig(strategy=name).strategy_object()
        assert type(strategy) is cls and strategy.name == name


def test_a_level_given_its_first_model_output_makes_one_call_less_and_the_same_steps():
    # The hook LeRobot's steering uses: the caller has already made the level's first call.
    from ldmg.sampler import DDIMProcess, LevelLoop

    model, scorer = _model(), ClassifierScorer(_classifier(), 0, [1, 2, 3])
    sampler = _guided(repeat_mode="renoise")
    x = torch.randn(3, 16, 2, generator=torch.Generator().manual_seed(6))
    outs = []
    for given in (False, True):
        loop = LevelLoop(
            DDIMProcess(sampler), sampler.guidance, model, None, scorer, 10,
            generator=torch.Generator().manual_seed(0),
        )  # fmt: skip
        k = torch.full((3,), 70, dtype=torch.long)
        first = model(x, k, None).detach() if given else None
        outs.append((loop.level(3, 70, x, guided=True, first_out=first), loop))
    (a, la), (b, lb) = outs
    assert torch.equal(a, b)
    assert (la.denoiser_calls, lb.denoiser_calls) == (2, 1)
    assert la.scorer_calls == lb.scorer_calls == 2


@pytest.mark.parametrize("strategy", ["rule", "itps", "best_of_n"])
def test_guided_sampling_works_under_inference_mode_and_gives_the_same_samples(strategy):
    model, scorer = _model(), ClassifierScorer(_classifier(), 0, [1, 2, 3])
    cfg = GuidanceConfig(rule="ldmg", scale=2.0, repeats=2, strategy=strategy, n_samples=2)
    sampler = GuidedDDIMSampler(guidance=cfg)

    def run():
        gen = torch.Generator().manual_seed(3)
        return sampler.sample(model, None, (3, 16, 2), scorer=scorer, generator=gen)

    want = run()
    with torch.inference_mode():
        got = run()
    assert got.actions.is_inference() and torch.equal(got.actions, want.actions)
    assert got.scorer_calls == want.scorer_calls > 0
