"""Properties of the guidance rules that the paper states (Sec. II.C) and the contract."""

import itertools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ldmg.guidance import (
    additive,
    apply_rule,
    ldmg,
    ldmg_dense,
    modulation_eigenvalues,
    modulation_matrix_dense,
    negative_flow,
    perp_neg,
    positive,
)

F64 = torch.float64


def _random(b: int, j: int, d: int, seed: int = 0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(b, d, generator=g, dtype=dtype)
    dist = torch.rand(b, j, generator=g, dtype=dtype) * 3 + 0.05
    dist_grad = torch.randn(b, j, d, generator=g, dtype=dtype)
    return f, dist, dist_grad


@pytest.mark.parametrize("d", [2, 32, 112])
@pytest.mark.parametrize("j", [1, 3])
def test_rank1_matches_dense_construction(d, j):
    f, dist, dist_grad = _random(6, j, d, seed=d + j)
    fast = ldmg(f, dist, dist_grad, rho=0.5)
    dense = ldmg_dense(f, dist, dist_grad, rho=0.5)
    rel = (fast - dense).norm(dim=-1) / dense.norm(dim=-1)
    assert rel.max().item() < 1e-6


@pytest.mark.parametrize("d", [2, 32, 112])
def test_dense_matrix_has_the_stated_eigen_structure(d):
    _, dist, dist_grad = _random(3, 1, d, seed=7)
    m = modulation_matrix_dense(dist_grad[:, 0], dist[:, 0], rho=0.5)
    _, lam_n, lam_e = modulation_eigenvalues(dist, 0.5)
    n = dist_grad[:, 0] / dist_grad[:, 0].norm(dim=-1, keepdim=True)
    # M n = lambda_n n, and M t = lambda_e t for t orthogonal to n.
    torch.testing.assert_close((m @ n[:, :, None])[:, :, 0], lam_n * n)
    t = torch.randn(3, d, dtype=F64)
    t = t - (t * n).sum(-1, keepdim=True) * n
    torch.testing.assert_close((m @ t[:, :, None])[:, :, 0], lam_e * t)
    assert torch.linalg.matrix_rank(m).min().item() == d


def test_product_order_applies_last_obstacle_first():
    f, dist, dist_grad = _random(4, 2, 8, seed=3)
    m1 = modulation_matrix_dense(dist_grad[:, 0], dist[:, 0])
    m2 = modulation_matrix_dense(dist_grad[:, 1], dist[:, 1])
    expected = (m1 @ m2 @ f[:, :, None])[:, :, 0]
    torch.testing.assert_close(ldmg(f, dist, dist_grad), expected)
    swapped = (m2 @ m1 @ f[:, :, None])[:, :, 0]
    assert not torch.allclose(expected, swapped)


def test_cancellation_free_where_additive_is_exactly_zero():
    # One obstacle straight ahead: f- = -f, so the additive sum vanishes exactly.
    f = torch.tensor([[1.0, 2.0, -0.5, 0.25]], dtype=F64)
    dist = torch.tensor([[0.7]], dtype=F64)
    dist_grad = -f[:, None, :]
    assert additive(f, dist, dist_grad).abs().max().item() == 0.0
    g = ldmg(f, dist, dist_grad)
    gamma = 1 + 0.7**2
    torch.testing.assert_close(g, (1 - 1 / gamma) * f)  # compressed, not cancelled
    assert g.norm().item() > 0


@given(seed=st.integers(0, 10_000), j=st.integers(1, 5), d=st.integers(2, 40))
@settings(max_examples=60, deadline=None)
def test_g_is_zero_iff_f_is_zero_when_every_gamma_exceeds_one(seed, j, d):
    f, dist, dist_grad = _random(4, j, d, seed=seed)
    g = ldmg(f, dist, dist_grad)
    assert (g.norm(dim=-1) > 0).all()
    assert ldmg(torch.zeros_like(f), dist, dist_grad).abs().max().item() == 0.0
    # Full rank: the product maps f to g invertibly (smallest singular value > 0).
    m = torch.eye(d, dtype=F64).expand(4, d, d)
    for jj in range(j):
        m = m @ modulation_matrix_dense(dist_grad[:, jj], dist[:, jj])
    assert torch.linalg.svdvals(m).min().item() > 0


@given(seed=st.integers(0, 10_000), d=st.integers(2, 64))
@settings(max_examples=60, deadline=None)
def test_norm_bounded_below_by_tangential_component(seed, d):
    f, dist, dist_grad = _random(8, 1, d, seed=seed)
    n = dist_grad[:, 0] / dist_grad[:, 0].norm(dim=-1, keepdim=True)
    f_perp = f - (f * n).sum(-1, keepdim=True) * n
    g = ldmg(f, dist, dist_grad)
    assert (g.norm(dim=-1) >= f_perp.norm(dim=-1) * (1 - 1e-12)).all()
    # And it is the stated decomposition: lambda_n f_par + lambda_e f_perp.
    _, lam_n, lam_e = modulation_eigenvalues(dist, 0.5)
    torch.testing.assert_close(g, lam_n * (f - f_perp) + lam_e * f_perp)


def test_recovers_positive_flow_far_from_every_obstacle():
    f, _, dist_grad = _random(5, 3, 16, seed=11)
    errs = []
    for far in [1.0, 10.0, 100.0, 1e4]:
        dist = torch.full((5, 3), far, dtype=F64)
        errs.append(((ldmg(f, dist, dist_grad) - f).norm() / f.norm()).item())
    assert all(a > b for a, b in itertools.pairwise(errs))
    assert errs[-1] < 1e-6


def test_on_the_level_set_the_normal_component_is_removed():
    f, _, dist_grad = _random(3, 1, 8, seed=5)
    for d0 in [0.0, -2.0]:  # a soft-min distance can dip below 0: clamped, Gamma = 1
        g = ldmg(f, torch.full((3, 1), d0, dtype=F64), dist_grad)
        n = dist_grad[:, 0] / dist_grad[:, 0].norm(dim=-1, keepdim=True)
        assert (g * n).sum(-1).abs().max().item() < 1e-12
        assert torch.isfinite(g).all()


def test_zero_norm_obstacle_gradient_is_left_out():
    f, dist, dist_grad = _random(3, 2, 8, seed=2)
    dist_grad[:, 1] = 0.0
    only_first = ldmg(f, dist[:, :1], dist_grad[:, :1])
    torch.testing.assert_close(ldmg(f, dist, dist_grad), only_first)


def test_inflow_only_leaves_outward_flow_uncompressed():
    f, dist, dist_grad = _random(64, 1, 6, seed=9)
    n = dist_grad[:, 0] / dist_grad[:, 0].norm(dim=-1, keepdim=True)
    g = ldmg(f, dist, dist_grad, inflow_only=True)
    g_eq7 = ldmg(f, dist, dist_grad)
    outward = (f * n).sum(-1) >= 0
    assert outward.any() and (~outward).any()
    # Away from the obstacle: the normal component is kept as it is.
    torch.testing.assert_close((g * n).sum(-1)[outward], (f * n).sum(-1)[outward])
    # Toward it: the same as eq. 7.
    torch.testing.assert_close(g[~outward], g_eq7[~outward])


def test_negative_flow_weightings():
    _f, dist, dist_grad = _random(4, 3, 10, seed=4)
    w = torch.softmax(-dist, dim=1)
    torch.testing.assert_close(negative_flow(dist, dist_grad), (w[:, :, None] * dist_grad).sum(1))
    torch.testing.assert_close(negative_flow(dist, dist_grad, "mean"), dist_grad.mean(1))
    # logsumexp: -grad of d- = log sum_j exp(-d_j), checked by autograd through a toy map.
    x = torch.randn(4, 10, dtype=F64, requires_grad=True)
    a = torch.randn(3, 10, dtype=F64)
    dj = (x[:, None, :] - a[None]).pow(2).sum(-1)  # (B, J)
    (gd,) = torch.autograd.grad(dj.sum(), x, retain_graph=True)
    jac = torch.stack(
        [torch.autograd.grad(dj[:, i].sum(), x, retain_graph=True)[0] for i in range(3)], 1
    )
    d_minus = torch.logsumexp(-dj, dim=1)
    (grad_dm,) = torch.autograd.grad(d_minus.sum(), x)
    torch.testing.assert_close(negative_flow(dj.detach(), jac), -grad_dm)
    assert gd.shape == (4, 10)


@pytest.mark.parametrize("negatives", ["logsumexp", "mean"])
def test_additive_and_perp_neg_formulas(negatives):
    f, dist, dist_grad = _random(6, 3, 12, seed=8)
    fm = negative_flow(dist, dist_grad, negatives)
    torch.testing.assert_close(additive(f, dist, dist_grad, negatives), f + fm)
    g = perp_neg(f, dist, dist_grad, negatives)
    proj = (f * fm).sum(-1, keepdim=True) / (f * f).sum(-1, keepdim=True) * f
    torch.testing.assert_close(g, f + fm - proj)
    # What Perp-Neg adds to f is orthogonal to f.
    assert ((g - f) * f).sum(-1).abs().max().item() < 1e-10


def test_perp_neg_with_zero_f_is_finite():
    f, dist, dist_grad = _random(2, 3, 4, seed=1)
    g = perp_neg(torch.zeros_like(f), dist, dist_grad)
    torch.testing.assert_close(g, negative_flow(dist, dist_grad))


def test_positive_and_dispatch():
    f, dist, dist_grad = _random(2, 3, 4)
    assert positive(f) is f
    torch.testing.assert_close(
        apply_rule("ldmg_inflow", f, dist, dist_grad), ldmg(f, dist, dist_grad, inflow_only=True)
    )
    with pytest.raises(ValueError, match="rule must be one of"):
        apply_rule("sum", f, dist, dist_grad)
    with pytest.raises(ValueError, match="negatives"):
        additive(f, dist, dist_grad, negatives="max")
    with pytest.raises(ValueError, match="rho must be > 0"):
        ldmg(f, dist, dist_grad, rho=0.0)
    with pytest.raises(ValueError, match="dist_grad must be"):
        ldmg(f, dist, dist_grad[:, :2])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtypes_preserved(dtype):
    f, dist, dist_grad = _random(3, 3, 32, dtype=dtype)
    for rule in ["positive", "additive", "perp_neg", "ldmg", "ldmg_inflow"]:
        g = apply_rule(rule, f, dist, dist_grad)
        assert g.dtype == dtype and g.shape == f.shape


_extreme = st.sampled_from([0.0, -0.0, 1e-30, -1e-30, 1e-8, 1.0, -1.0, 1e8, -1e8, 1e15, -1e15])


@given(
    data=st.data(),
    j=st.integers(1, 4),
    d=st.integers(1, 12),
    dtype=st.sampled_from([torch.float32, torch.float64]),
    rho=st.sampled_from([0.05, 0.5, 1.0, 5.0]),
)
@settings(max_examples=200, deadline=None)
def test_fuzz_extreme_inputs_give_finite_outputs(data, j, d, dtype, rho):
    b = 2
    vals = st.lists(st.one_of(_extreme, st.floats(-1e6, 1e6)), min_size=1, max_size=1)

    def tensor(*shape):
        n = math.prod(shape)
        xs = [data.draw(vals)[0] for _ in range(n)]
        return torch.tensor(xs, dtype=dtype).reshape(shape)

    f, dist, dist_grad = tensor(b, d), tensor(b, j), tensor(b, j, d)
    for rule in ["positive", "additive", "perp_neg", "ldmg", "ldmg_inflow"]:
        g = apply_rule(rule, f, dist, dist_grad, "logsumexp", rho)
        assert torch.isfinite(g).all(), (rule, f, dist, dist_grad, g)
    for neg in ["logsumexp", "mean"]:
        assert torch.isfinite(perp_neg(f, dist, dist_grad, neg)).all()


def test_registry_lists_the_built_in_rules_and_dispatches_to_them():
    from ldmg.guidance import apply_rule, get_rule, register_rule, rule_names

    assert rule_names() == ("positive", "additive", "perp_neg", "ldmg", "ldmg_inflow")
    assert rule_names(with_none=True)[0] == "none"
    g = torch.Generator().manual_seed(0)
    f, dist, dg = (
        torch.randn(3, 8, generator=g),
        torch.rand(3, 2, generator=g),
        torch.randn(3, 2, 8),
    )
    assert torch.equal(apply_rule("ldmg_inflow", f, dist, dg), ldmg(f, dist, dg, inflow_only=True))
    assert torch.equal(get_rule("additive")(f, dist, dg, "mean"), additive(f, dist, dg, "mean"))
    with pytest.raises(ValueError, match="rule must be one of"):
        get_rule("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_rule("ldmg", lambda f, d, g, **_: f, "another")
    with pytest.raises(ValueError, match="identifier"):
        register_rule("none", lambda f, d, g, **_: f, "reserved")
