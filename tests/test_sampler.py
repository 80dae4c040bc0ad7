"""The guided DDIM sampler: exact equivalence to diffusers at s = 0, repeats, guidance."""

import pytest
import torch

from ldmg.guidance import RULES
from ldmg.sampler import GuidanceConfig, GuidedDDIMSampler
from ldmg.schedule import NoiseScheduleConfig
from ldmg.scorers import ClassifierScorer


def _model():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(33, 64), torch.nn.Mish(), torch.nn.Linear(64, 32))

    def model(x, k, cond):
        return net(torch.cat([x.flatten(1), k[:, None].float() / 100], 1)).view_as(x)

    return model


def _classifier():
    torch.manual_seed(1)
    lin = torch.nn.Linear(32, 4)
    return lambda x, k, cond: lin(x.flatten(1))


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
    out = sampler.sample(model, None, x0.shape, scorer=scorer, x_init=x0)
    assert torch.equal(out, _plain_ddim(model, x0))


def test_default_sampler_is_unguided_and_needs_no_scorer():
    model = _model()
    x0 = torch.randn(2, 16, 2)
    assert torch.equal(
        GuidedDDIMSampler().sample(model, None, x0.shape, x_init=x0), _plain_ddim(model, x0)
    )


def test_same_k_repeats_shift_the_distribution_even_unguided():
    model = _model()
    x0 = torch.randn(4, 16, 2, generator=torch.Generator().manual_seed(0))
    one = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=1))
    four = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeats=4))
    assert not torch.allclose(
        one.sample(model, None, x0.shape, x_init=x0), four.sample(model, None, x0.shape, x_init=x0)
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
            )
        )
    assert torch.equal(outs[0], outs[1])
    assert not torch.allclose(outs[0], outs[2])


def test_renoise_keeps_the_marginal_noise_level():
    # An oracle denoiser for data = 0: eps = x / sqrt(1 - abar). Renoising a clean
    # estimate back to level k must give variance 1 - abar_k.
    sampler = GuidedDDIMSampler(guidance=GuidanceConfig(rule="none", repeat_mode="renoise"))
    x = torch.zeros(20000, 1)
    xk = sampler._renoise(x, 50, torch.Generator().manual_seed(0))
    ratio = sampler._alpha_bar(50) / sampler._alpha_bar(40)
    assert abs(xk.var().item() - (1 - ratio)) < 0.02


def test_guidance_raises_target_probability():
    model, clf = _model(), _classifier()
    scorer = ClassifierScorer(clf, 0, [1, 2, 3])
    p = {}
    for rule in ["none", "positive", "additive", "ldmg"]:
        s = GuidedDDIMSampler(guidance=GuidanceConfig(rule=rule, scale=3.0, repeats=2))
        x = s.sample(
            model, None, (256, 16, 2), scorer=scorer, generator=torch.Generator().manual_seed(0)
        )
        p[rule] = torch.softmax(clf(x, None, None), -1)[:, 0].mean().item()
    assert p["positive"] > p["none"] + 0.05
    assert p["ldmg"] > p["none"] + 0.05
    assert p["additive"] > p["none"]


def test_diagnostics_per_denoiser_call():
    scorer = ClassifierScorer(_classifier(), 0, [1, 2, 3])
    s = GuidedDDIMSampler(guidance=GuidanceConfig(rule="additive", repeats=2))
    _x, diags = s.sample(_model(), None, (5, 16, 2), scorer=scorer, return_diagnostics=True)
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
