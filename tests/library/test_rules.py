"""Rules as objects: each rule a frozen dataclass of its own options, one registry of
rule classes, strict options, and the flat GuidanceConfig dispatch on top."""

import dataclasses

import pytest
import torch

from ldmg import guidance
from ldmg.guidance import (
    DNG,
    LDMG,
    Additive,
    GuidanceRule,
    LDMGInflow,
    PerpNeg,
    Positive,
    additive,
    apply_rule,
    dng,
    get_rule,
    ldmg,
    make_rule,
    perp_neg,
    register_rule,
    rule_class,
    rule_names,
)
from ldmg.sampler import GuidanceConfig, guidance_direction
from ldmg.scorers import Scores

F64 = torch.float64


def _inputs(b: int = 4, j: int = 3, d: int = 8, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(b, d, generator=g, dtype=F64)
    dist = torch.rand(b, j, generator=g, dtype=F64) * 2 + 0.05
    dist_grad = torch.randn(b, j, d, generator=g, dtype=F64)
    posterior = torch.rand(b, j, generator=g, dtype=F64)
    return f, dist, dist_grad, posterior


def test_the_registry_maps_each_built_in_name_to_its_class():
    want = {
        "positive": Positive,
        "additive": Additive,
        "perp_neg": PerpNeg,
        "ldmg": LDMG,
        "ldmg_inflow": LDMGInflow,
        "dng": DNG,
    }
    assert rule_names(with_posterior=True) == tuple(want)
    for name, cls in want.items():
        assert rule_class(name) is cls and cls.name == name
        assert get_rule(name).cls is cls and get_rule(name).summary == cls.summary
    assert get_rule("dng").needs_posterior and not get_rule("ldmg").needs_posterior


def test_each_rule_object_calls_its_pure_function_bit_for_bit():
    f, dist, dg, post = _inputs()
    cases = [
        (Positive(), f),
        (Additive(), additive(f, dist, dg)),
        (Additive(negatives="mean"), additive(f, dist, dg, "mean")),
        (PerpNeg(negatives="mean"), perp_neg(f, dist, dg, "mean")),
        (LDMG(rho=0.3), ldmg(f, dist, dg, 0.3)),
        (LDMGInflow(rho=2.0), ldmg(f, dist, dg, 2.0, inflow_only=True)),
        (DNG(), dng(f, dist, dg, post)),
    ]
    for rule, want in cases:
        assert torch.equal(rule(f, dist, dg, post), want), rule
    # only dng reads the posterior: the others give the same g without it
    for rule, want in cases[:-1]:
        assert torch.equal(rule(f, dist, dg), want), rule


def test_make_rule_takes_each_rules_own_options_and_nothing_else():
    assert make_rule("additive", negatives="mean") == Additive(negatives="mean")
    assert make_rule("ldmg", rho=0.25) == LDMG(rho=0.25)
    assert make_rule("positive") == Positive()
    with pytest.raises(ValueError, match=r"rule 'additive' takes no option 'rho'.*negatives"):
        make_rule("additive", rho=0.3)
    with pytest.raises(ValueError, match=r"rule 'ldmg' takes no option 'negatives'.*rho"):
        make_rule("ldmg", negatives="mean")
    with pytest.raises(ValueError, match=r"rule 'positive' takes no option 'rho'.*no options"):
        make_rule("positive", rho=0.5)
    with pytest.raises(ValueError, match="rule must be one of"):
        make_rule("sum")
    with pytest.raises(ValueError, match="rule must be one of"):
        make_rule("none")


def test_rule_options_are_validated_naming_the_field_and_the_rule():
    with pytest.raises(ValueError, match=r"negatives must be .*'max' \(rule 'perp_neg'\)"):
        PerpNeg(negatives="max")  # type: ignore[arg-type]
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"rho must be finite and > 0.*\(rule 'ldmg'\)"):
            LDMG(rho=bad)
    with pytest.raises(ValueError, match="rho"):
        LDMGInflow(rho=0.0)


def test_rule_objects_are_frozen_and_describe_themselves():
    rule = LDMG(rho=0.7)
    with pytest.raises(dataclasses.FrozenInstanceError):
        rule.rho = 0.1  # type: ignore[misc]
    assert rule.to_dict() == {"rule": "ldmg", "rho": 0.7}
    assert Additive.options() == ("negatives",) and DNG.options() == ()
    assert hash(LDMG(rho=0.7)) == hash(rule)


def test_config_builds_its_rule_object_from_the_flat_fields():
    cfg = GuidanceConfig(rule="additive", negatives="mean", rho=0.3)
    assert cfg.rule_object() == Additive(negatives="mean")  # rho: not additive's option
    assert GuidanceConfig(rule="ldmg", rho=0.3, negatives="mean").rule_object() == LDMG(rho=0.3)
    assert GuidanceConfig(rule="dng").rule_object() == DNG()
    assert GuidanceConfig(rule="none").rule_object() is None


def test_guidance_direction_goes_through_the_rule_object():
    f, dist, dg, post = _inputs(seed=2)
    s = Scores(d_pos=torch.zeros(4, dtype=F64), f=f, dist=dist, dist_grad=dg, posterior=post)
    for name in rule_names(with_posterior=True):
        cfg = GuidanceConfig(rule=name, negatives="mean", rho=0.8)
        want = cfg.rule_object()(f, dist, dg, post)
        assert torch.equal(guidance_direction(cfg, s), want), name
        assert torch.equal(want, apply_rule(name, f, dist, dg, "mean", 0.8, post)), name
    clipped = guidance_direction(GuidanceConfig(rule="positive", max_grad_norm=0.5), s)
    assert clipped.norm(dim=-1).max().item() <= 0.5 * (1 + 1e-12)
    with pytest.raises(ValueError, match="none"):
        guidance_direction(GuidanceConfig(rule="none"), s)


@pytest.fixture
def registry(monkeypatch):
    """A private copy of the registry, so that the rules registered here vanish after."""
    monkeypatch.setattr(guidance, "_REGISTRY", dict(guidance._REGISTRY))


def test_a_registered_rule_class_is_usable_by_name_and_in_the_config(registry):
    @dataclasses.dataclass(frozen=True)
    class Scaled(GuidanceRule):
        name = "scaled"
        summary = "c f"
        c: float = 2.0

        def __call__(self, f, dist, dist_grad, posterior=None):
            return self.c * f

    register_rule("scaled", Scaled)
    register_rule("scaled", Scaled)  # the same class again: a no-op
    f, dist, dg, _ = _inputs()
    assert "scaled" in rule_names()
    assert torch.equal(make_rule("scaled", c=3.0)(f, dist, dg), 3.0 * f)
    with pytest.raises(ValueError, match=r"takes no option 'rho'.*: c"):
        make_rule("scaled", rho=1.0)
    assert GuidanceConfig(rule="scaled").rule_object() == Scaled()
    twin = dataclasses.make_dataclass("Twin", [], bases=(Scaled,), frozen=True)
    with pytest.raises(ValueError, match="already registered"):
        register_rule("scaled", twin)  # another class under a taken name
    with pytest.raises(ValueError, match="named 'ldmg'"):
        register_rule("other", LDMG)


def test_a_registered_rule_function_gets_the_flat_options(registry):
    seen = []

    def fn(f, dist, dist_grad, *, negatives, rho):
        seen.append((negatives, rho))
        return rho * f

    register_rule("fn_rule", fn, "rho f")
    register_rule("fn_rule", fn, "rho f")  # the same function again: a no-op
    f, dist, dg, _ = _inputs()
    cfg = GuidanceConfig(rule="fn_rule", negatives="mean", rho=0.25)
    s = Scores(d_pos=torch.zeros(4, dtype=F64), f=f, dist=dist, dist_grad=dg)
    assert torch.equal(guidance_direction(cfg, s), 0.25 * f)
    assert seen == [("mean", 0.25)]
    assert rule_class("fn_rule").options() == ("negatives", "rho")
    with pytest.raises(ValueError, match="already registered"):
        register_rule("fn_rule", lambda f, d, g, **_: f, "another")


def test_flat_dispatch_passes_each_rule_only_the_options_it_takes():
    f, dist, dg, _ = _inputs(seed=5)
    # rho does not reach additive, negatives does not reach ldmg (and is not validated there)
    assert torch.equal(
        apply_rule("additive", f, dist, dg, "mean", 123.0), Additive("mean")(f, dist, dg)
    )
    assert torch.equal(apply_rule("ldmg", f, dist, dg, "max", 0.4), LDMG(0.4)(f, dist, dg))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="negatives"):
        apply_rule("additive", f, dist, dg, "max")  # type: ignore[arg-type]
