"""Guidance composition rules as pure tensor functions.

Every rule maps the attractive flow and the per-obstacle distances to one guidance
direction ``g`` in flattened action-chunk space, to be injected into a DDIM step as
``eps_hat = eps - s * sqrt(1 - alpha_bar_k) * g`` (paper eq. 2).

Shapes (B: batch, J: obstacles, D: flattened action chunk, e.g. 16 x 2 = 32):

- ``f``:         (B, D)     attractive flow, grad of d+ (eq. 3)
- ``dist``:      (B, J)     soft-min distance d_j to each obstacle (eq. 4)
- ``dist_grad``: (B, J, D)  grad of d_j; it points away from obstacle j
- ``posterior``: (B, J)     p(obstacle j | o, x_k), only for the rules that need it (dng)

No rule touches a model or an environment; all work on any dtype and device.
The defaults are the paper's equations read literally; the other options are the
readings the paper leaves open (see the README's ablation).

Each registered rule is also a small frozen dataclass carrying its own options
(:class:`Positive`, :class:`Additive`, :class:`PerpNeg`, :class:`LDMG`, :class:`LDMGInflow`,
:class:`DNG`), built by name with :func:`make_rule` (an option the rule does not take is a
ValueError) and called as ``rule(f, dist, dist_grad, posterior) -> g``; the objects call the
pure functions below. :func:`apply_rule` and :class:`Rule` keep the flat
``(negatives, rho)`` dispatch of :class:`ldmg.GuidanceConfig`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar, Literal, cast, overload

import torch
from torch import Tensor

Negatives = Literal["logsumexp", "mean"]
RuleName = Literal["positive", "additive", "perp_neg", "ldmg", "ldmg_inflow", "dng"]


def _check(f: Tensor, dist: Tensor, dist_grad: Tensor) -> None:
    if f.ndim != 2:
        raise ValueError(f"f must be (B, D), got shape {tuple(f.shape)}")
    b, d = f.shape
    if dist.ndim != 2 or dist.shape[0] != b:
        raise ValueError(f"dist must be (B={b}, J), got shape {tuple(dist.shape)}")
    j = dist.shape[1]
    if dist_grad.shape != (b, j, d):
        raise ValueError(
            f"dist_grad must be (B={b}, J={j}, D={d}), got shape {tuple(dist_grad.shape)}"
        )


def _unit(v: Tensor) -> tuple[Tensor, Tensor]:
    """Unit vectors along the last dim, robust to tiny and huge entries.

    Returns ``(u, ok)``: ``u`` has the shape of ``v`` (zeros where ``v`` is zero), ``ok``
    is a bool mask of the leading dims, False where the vector has no direction.
    """
    scale = v.abs().amax(dim=-1, keepdim=True)
    ok = (scale > 0) & torch.isfinite(scale)
    safe = torch.where(ok, scale, torch.ones_like(scale))
    w = v / safe
    norm = torch.linalg.vector_norm(w, dim=-1, keepdim=True)
    u = torch.where(ok, w / norm.clamp_min(torch.finfo(v.dtype).tiny), torch.zeros_like(w))
    return u, ok.squeeze(-1)


def negative_flow(dist: Tensor, dist_grad: Tensor, negatives: Negatives = "logsumexp") -> Tensor:
    """The repulsive flow f- = -grad d-, (B, D).

    ``logsumexp`` (eq. 1): d- = log sum_j exp(-d_j), so f- = sum_j softmax(-d)_j grad d_j:
    the nearest obstacle dominates. ``mean`` (DynaGuide's toy weights, -1/J on each
    obstacle's log-probability): f- = (1/J) sum_j grad d_j.
    """
    if dist.shape[1] == 0:
        return dist_grad.new_zeros(dist_grad.shape[0], dist_grad.shape[2])
    if negatives == "logsumexp":
        w = torch.softmax(-dist, dim=1)
    elif negatives == "mean":
        w = torch.full_like(dist, 1.0 / dist.shape[1])
    else:
        raise ValueError(f"negatives must be 'logsumexp' or 'mean', got {negatives!r}")
    return torch.einsum("bj,bjd->bd", w, dist_grad)


def objective(d_pos: Tensor, dist: Tensor, negatives: Negatives = "logsumexp") -> Tensor:
    """The steering objective d = d+ - d- of eq. 1 from its parts, (B,).

    d_pos: (B,); dist: (B, J). ``logsumexp``: d- = log sum_j exp(-d_j) (eq. 1);
    ``mean``: d- = -(1/J) sum_j d_j. Its gradient is f + f- (:func:`negative_flow`);
    with J = 0, d = d+.
    """
    if dist.shape[1] == 0:
        return d_pos
    if negatives == "logsumexp":
        d_neg = torch.logsumexp(-dist, dim=1)
    elif negatives == "mean":
        d_neg = -dist.mean(dim=1)
    else:
        raise ValueError(f"negatives must be 'logsumexp' or 'mean', got {negatives!r}")
    return d_pos - d_neg


def positive(f: Tensor, dist: Tensor | None = None, dist_grad: Tensor | None = None) -> Tensor:
    """Positive-only guidance, g = f: the baseline that ignores obstacles. (B, D)."""
    return f


def additive(
    f: Tensor, dist: Tensor, dist_grad: Tensor, negatives: Negatives = "logsumexp"
) -> Tensor:
    """Additive composition (DynaGuide, eq. 1): g = f + f-. (B, D)."""
    _check(f, dist, dist_grad)
    return f + negative_flow(dist, dist_grad, negatives)


def perp_neg(
    f: Tensor, dist: Tensor, dist_grad: Tensor, negatives: Negatives = "logsumexp"
) -> Tensor:
    """Perp-Neg: g = f + (f- - proj_f f-), the part of f- orthogonal to f. (B, D).

    Where f = 0 the projection is taken as zero (g = f-).
    """
    _check(f, dist, dist_grad)
    fm = negative_flow(dist, dist_grad, negatives)
    u, _ = _unit(f)
    return f + fm - (u * fm).sum(-1, keepdim=True) * u


def modulation_eigenvalues(dist: Tensor, rho: float = 0.5) -> tuple[Tensor, Tensor, Tensor]:
    """Eqs. 5 and 7: (Gamma, lambda_n, lambda_e), each (B, J).

    Distances <= 0 (a log-sum-exp soft-min can dip below zero) are clamped to 0, so
    Gamma = 1 there (lambda_n = 0: the normal component is removed entirely).
    """
    if not rho > 0:
        raise ValueError(f"rho must be > 0, got {rho}")
    gamma = 1.0 + dist.clamp_min(0.0).pow(1.0 / rho)
    inv = 1.0 / gamma
    return gamma, 1.0 - inv, 1.0 + inv


def ldmg(
    f: Tensor,
    dist: Tensor,
    dist_grad: Tensor,
    rho: float = 0.5,
    inflow_only: bool = False,
) -> Tensor:
    """Latent Dynamics Modulation Guidance, eqs. 5-8: g = M_1 M_2 ... M_J f. (B, D).

    Each M_j = E_j D_j E_j^-1 with an orthonormal eigenbasis E_j = [n_j, T_j], which is
    exactly the rank-1 update ``M v = l_e v + (l_n - l_e) n (n . v)``; M_J is applied
    first. An obstacle whose gradient has zero norm is left out (M_j = I).

    ``inflow_only`` (the "tail effect" rule of Khansari-Zadeh and Billard): where the
    vector M_j acts on already points away from obstacle j (n_j . v >= 0), lambda_n is
    replaced by 1, so only flow toward an obstacle is compressed.
    """
    _check(f, dist, dist_grad)
    _, lam_n, lam_e = modulation_eigenvalues(dist, rho)
    n, ok = _unit(dist_grad)  # (B, J, D), (B, J)
    v = f
    for j in reversed(range(dist.shape[1])):
        nj = n[:, j]
        proj = (nj * v).sum(-1, keepdim=True)  # (B, 1)
        ln = lam_n[:, j : j + 1]
        le = lam_e[:, j : j + 1]
        if inflow_only:
            ln = torch.where(proj >= 0, torch.ones_like(ln), ln)
        mv = le * v + (ln - le) * proj * nj
        v = torch.where(ok[:, j : j + 1], mv, v)
    return v


def modulation_matrix_dense(dist_grad_j: Tensor, dist_j: Tensor, rho: float = 0.5) -> Tensor:
    """Reference dense construction M_j = E D E^-1 of eqs. 6-7, (B, D, D).

    Builds an orthonormal basis E = [n, T] by QR and inverts it explicitly, as the
    modulation literature does. Slow (O(D^3)); for tests and the benchmark only.
    ``dist_grad_j``: (B, D), ``dist_j``: (B,).
    """
    b, d = dist_grad_j.shape
    n, ok = _unit(dist_grad_j)
    _, lam_n, lam_e = modulation_eigenvalues(dist_j[:, None], rho)
    eye = torch.eye(d, dtype=n.dtype, device=n.device).expand(b, d, d)
    # QR of [n, I] gives an orthonormal basis whose first column is +-n.
    q, _ = torch.linalg.qr(torch.cat([n[:, :, None], eye], dim=2))
    e = q[:, :, :d]
    diag = torch.cat([lam_n, lam_e.expand(b, d - 1)], dim=1)
    m = e @ torch.diag_embed(diag) @ torch.linalg.inv(e)
    return torch.where(ok[:, None, None], m, eye)


def ldmg_dense(f: Tensor, dist: Tensor, dist_grad: Tensor, rho: float = 0.5) -> Tensor:
    """Eq. 8 with dense matrices, (B, D): the slow reference for :func:`ldmg`."""
    _check(f, dist, dist_grad)
    v = f
    for j in reversed(range(dist.shape[1])):
        m = modulation_matrix_dense(dist_grad[:, j], dist[:, j], rho)
        v = (m @ v[:, :, None])[:, :, 0]
    return v


def dng(f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None) -> Tensor:
    """Dynamic Negative Guidance (Koulischer et al., ICLR 2025) with the attractive flow:
    g = f + sum_j w_j grad d_j, w_j = p_j / (1 - p_j), p_j = posterior[:, j]. (B, D).

    DNG samples p(x | not c) ~ p(x) (1 - p(c | x)), whose score adds
    grad log(1 - p(c | x)) = -(p / (1 - p)) grad log p(c | x); with this project's
    d_j = -log p(obstacle j | o, x_k) that is (p_j / (1 - p_j)) grad d_j. Removing every
    obstacle, p(x) prod_j (1 - p_j), sums the J terms. DNG estimates p by tracking the
    denoising chain; the noise-augmented classifier gives it directly. The paper's lambda
    is the sampler's scale s (eq. 2), shared with f. The weight vanishes where an obstacle
    is improbable and grows without bound as p_j -> 1 (1 - p_j is floored at the dtype's
    eps to stay finite; ``max_grad_norm`` bounds g).

    posterior: (B, J) in [0, 1]; None raises ValueError (the scorer gave no posterior).
    """
    _check(f, dist, dist_grad)
    if posterior is None:
        raise ValueError(
            "rule 'dng' needs the scorer's per-obstacle posterior (Scores.posterior); "
            "this scorer leaves it None (ClassifierScorer fills it)"
        )
    if posterior.shape != dist.shape:
        raise ValueError(
            f"posterior must be (B, J) = {tuple(dist.shape)}, got {tuple(posterior.shape)}"
        )
    p = posterior.to(dist_grad.dtype).clamp(0.0, 1.0)
    odds = p / (1.0 - p).clamp_min(torch.finfo(p.dtype).eps)
    return f + torch.einsum("bj,bjd->bd", odds, dist_grad)


def cosine(a: Tensor, b: Tensor) -> Tensor:
    """Cosine similarity along the last dim, 0 where either vector is zero. (...,)."""
    tiny = torch.finfo(a.dtype).tiny
    return (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(tiny)


# -- rules as objects ------------------------------------------------------------------------

NEGATIVES: tuple[str, ...] = ("logsumexp", "mean")


def check_negatives(value: object, where: str = "") -> None:
    """ValueError naming the field unless ``value`` is one of :data:`NEGATIVES`."""
    if value not in NEGATIVES:
        raise ValueError(f"negatives must be 'logsumexp' or 'mean', got {value!r}{where}")


def check_rho(value: float, where: str = "") -> None:
    """ValueError naming the field unless ``value`` is finite and > 0 (eq. 5's exponent)."""
    if not (value > 0 and value < float("inf")):
        raise ValueError(f"rho must be finite and > 0, got {value}{where}")


@dataclass(frozen=True)
class GuidanceRule:
    """A guidance rule with its options: a small frozen dataclass, callable as
    ``rule(f (B, D), dist (B, J), dist_grad (B, J, D), posterior (B, J) | None) -> g (B, D)``.

    Each subclass's dataclass fields are the options it takes (validated at construction);
    ``name`` is its registry name, ``needs_posterior`` says whether it reads ``posterior``
    (the other rules ignore it). The rules call the pure functions of this module.
    """

    name: ClassVar[str] = ""
    summary: ClassVar[str] = ""
    needs_posterior: ClassVar[bool] = False

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        raise NotImplementedError

    @classmethod
    def options(cls) -> tuple[str, ...]:
        """The names of the options this rule takes (its dataclass fields)."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_flat(cls, negatives: str = "logsumexp", rho: float = 0.5) -> GuidanceRule:
        """The rule built from the flat options every :class:`ldmg.GuidanceConfig` carries,
        keeping those this rule takes (an option it does not take is not passed to it)."""
        flat = {"negatives": negatives, "rho": rho}
        return cls(**{k: flat[k] for k in cls.options() if k in flat})

    def to_dict(self) -> dict[str, Any]:
        """``{"rule": name, **options}``."""
        return {"rule": self.name, **asdict(self)}


def _where(rule: str) -> str:
    return f" (rule {rule!r})"


@dataclass(frozen=True)
class Positive(GuidanceRule):
    """g = f: positive-only guidance, the baseline that ignores obstacles. No options."""

    name: ClassVar[str] = "positive"
    summary: ClassVar[str] = "f alone (ignores obstacles)"

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return positive(f)


@dataclass(frozen=True)
class Additive(GuidanceRule):
    """g = f + f-, DynaGuide's sum (eq. 1); ``negatives`` weights f- (:func:`negative_flow`)."""

    name: ClassVar[str] = "additive"
    summary: ClassVar[str] = "f + f-, DynaGuide's sum (eq. 1)"
    negatives: Negatives = "logsumexp"

    def __post_init__(self) -> None:
        check_negatives(self.negatives, _where(self.name))

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return additive(f, dist, dist_grad, self.negatives)


@dataclass(frozen=True)
class PerpNeg(GuidanceRule):
    """g = f + the part of f- orthogonal to f (Perp-Neg); ``negatives`` weights f-."""

    name: ClassVar[str] = "perp_neg"
    summary: ClassVar[str] = "f + the part of f- orthogonal to f"
    negatives: Negatives = "logsumexp"

    def __post_init__(self) -> None:
        check_negatives(self.negatives, _where(self.name))

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return perp_neg(f, dist, dist_grad, self.negatives)


@dataclass(frozen=True)
class LDMG(GuidanceRule):
    """g = M_1 ... M_J f, LDMG (eqs. 4-8); ``rho`` is eq. 5's exponent."""

    name: ClassVar[str] = "ldmg"
    summary: ClassVar[str] = "M_1 ... M_J f, one modulation matrix per obstacle (eqs. 4-8)"
    rho: float = 0.5

    def __post_init__(self) -> None:
        check_rho(self.rho, _where(self.name))

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return ldmg(f, dist, dist_grad, self.rho)


@dataclass(frozen=True)
class LDMGInflow(GuidanceRule):
    """LDMG compressing only flow toward an obstacle (``ldmg(..., inflow_only=True)``)."""

    name: ClassVar[str] = "ldmg_inflow"
    summary: ClassVar[str] = "LDMG compressing only flow toward an obstacle (tail effect)"
    rho: float = 0.5

    def __post_init__(self) -> None:
        check_rho(self.rho, _where(self.name))

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return ldmg(f, dist, dist_grad, self.rho, inflow_only=True)


@dataclass(frozen=True)
class DNG(GuidanceRule):
    """Dynamic Negative Guidance with the attractive flow (:func:`dng`); reads the
    scorer's posterior (B, J). No options."""

    name: ClassVar[str] = "dng"
    summary: ClassVar[str] = (
        "f + sum_j p_j/(1-p_j) grad d_j, Dynamic Negative Guidance (needs the posterior)"
    )
    needs_posterior: ClassVar[bool] = True

    def __call__(
        self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
    ) -> Tensor:
        return dng(f, dist, dist_grad, posterior)


# A rule function for :func:`register_rule`: ``fn(f, dist, dist_grad, *, negatives, rho)``
# (and ``posterior`` for the rules that need it) -> g (B, D).
RuleFn = Callable[..., Tensor]


def _function_rule(
    name: str, fn: RuleFn, summary: str, needs_posterior: bool
) -> type[GuidanceRule]:
    """A rule class around a rule function: it takes the options ``negatives`` and ``rho``,
    which the function receives as keywords (with ``posterior`` if it needs it)."""

    @dataclass(frozen=True)
    class FunctionRule(GuidanceRule):
        negatives: Negatives = "logsumexp"
        rho: float = 0.5

        def __post_init__(self) -> None:
            check_negatives(self.negatives, _where(self.name))
            check_rho(self.rho, _where(self.name))

        def __call__(
            self, f: Tensor, dist: Tensor, dist_grad: Tensor, posterior: Tensor | None = None
        ) -> Tensor:
            if self.needs_posterior:
                return fn(
                    f, dist, dist_grad, negatives=self.negatives, rho=self.rho, posterior=posterior
                )
            return fn(f, dist, dist_grad, negatives=self.negatives, rho=self.rho)

    FunctionRule.name = name
    FunctionRule.summary = summary
    FunctionRule.needs_posterior = needs_posterior
    FunctionRule.function = fn  # type: ignore[attr-defined]
    FunctionRule.__name__ = FunctionRule.__qualname__ = f"FunctionRule_{name}"
    return FunctionRule


@dataclass(frozen=True)
class Rule:
    """A registry entry: a rule's name and its class (:class:`GuidanceRule` subclass).

    ``make(**options)`` builds the rule object (options it does not take raise ValueError);
    calling the entry with the flat options, ``entry(f, dist, dist_grad, negatives, rho,
    posterior)``, builds it with :meth:`GuidanceRule.from_flat` and applies it, (B, D).
    """

    name: str
    cls: type[GuidanceRule]

    @property
    def summary(self) -> str:
        return self.cls.summary

    @property
    def needs_posterior(self) -> bool:
        return self.cls.needs_posterior

    def make(self, **options: Any) -> GuidanceRule:
        """The rule object with these options (ValueError naming any it does not take)."""
        accepted = self.cls.options()
        unknown = [k for k in options if k not in accepted]
        if unknown:
            takes = ", ".join(accepted) if accepted else "no options"
            raise ValueError(
                f"rule {self.name!r} takes no option {unknown[0]!r}; it accepts: {takes}"
            )
        return self.cls(**options)

    def __call__(
        self,
        f: Tensor,
        dist: Tensor,
        dist_grad: Tensor,
        negatives: Negatives = "logsumexp",
        rho: float = 0.5,
        posterior: Tensor | None = None,
    ) -> Tensor:
        return self.cls.from_flat(negatives, rho)(f, dist, dist_grad, posterior)


# The one registry: name -> rule class, in registration order.
_REGISTRY: dict[str, type[GuidanceRule]] = {}


def register_rule(
    name: str,
    rule: type[GuidanceRule] | RuleFn,
    summary: str = "",
    *,
    needs_posterior: bool = False,
) -> Rule:
    """Add a rule under ``name``: a :class:`GuidanceRule` subclass whose ``name`` is
    ``name`` (its ``summary`` and ``needs_posterior`` are the class's), or a rule function
    ``fn(f, dist, dist_grad, *, negatives, rho) -> g`` (with ``needs_posterior``:
    ``fn(..., *, negatives, rho, posterior)``), wrapped in a class taking those two options.

    The sampler, the CLIs and the benchmarks take their rule lists from here, so a rule
    registered before they are built is usable everywhere. Re-registering the same class or
    function is a no-op; another under a taken name raises ValueError.
    """
    if not name.isidentifier() or name == "none":
        raise ValueError(f"rule name must be an identifier other than 'none', got {name!r}")
    have = _REGISTRY.get(name)
    if isinstance(rule, type) and issubclass(rule, GuidanceRule):
        if rule.name != name:
            raise ValueError(f"rule class {rule.__name__} is named {rule.name!r}, not {name!r}")
        if have is not None and have is not rule:
            raise ValueError(f"rule {name!r} is already registered")
        cls = rule
    elif callable(rule):
        if have is not None:
            if getattr(have, "function", None) is not rule:
                raise ValueError(f"rule {name!r} is already registered")
            return Rule(name, have)
        cls = _function_rule(name, cast(RuleFn, rule), summary, needs_posterior)
    else:
        raise ValueError(f"rule must be a GuidanceRule subclass or a function, got {rule!r}")
    _REGISTRY[name] = cls
    return Rule(name, cls)


def get_rule(name: str) -> Rule:
    """The registered rule ``name`` (ValueError listing the known rules otherwise)."""
    try:
        return Rule(name, _REGISTRY[name])
    except KeyError:
        raise ValueError(
            f"rule must be one of {rule_names(with_posterior=True)}, got {name!r}"
        ) from None


def rule_class(name: RuleName | str) -> type[GuidanceRule]:
    """The class registered under ``name`` (ValueError listing the known rules otherwise)."""
    return get_rule(name).cls


@overload
def make_rule(name: Literal["positive"]) -> Positive: ...
@overload
def make_rule(name: Literal["additive"], *, negatives: Negatives = ...) -> Additive: ...
@overload
def make_rule(name: Literal["perp_neg"], *, negatives: Negatives = ...) -> PerpNeg: ...
@overload
def make_rule(name: Literal["ldmg"], *, rho: float = ...) -> LDMG: ...
@overload
def make_rule(name: Literal["ldmg_inflow"], *, rho: float = ...) -> LDMGInflow: ...
@overload
def make_rule(name: Literal["dng"]) -> DNG: ...
@overload
def make_rule(name: str, **options: Any) -> GuidanceRule: ...
def make_rule(name: str, **options: Any) -> GuidanceRule:
    """The rule object registered as ``name`` with ``options``, e.g.
    ``make_rule("ldmg", rho=0.5)``; an unknown name or an option the rule does not take
    raises ValueError (``make_rule("additive", rho=0.3)`` names rho, additive and
    ``negatives``, the one option additive accepts)."""
    return get_rule(name).make(**options)


def rule_names(with_none: bool = False, with_posterior: bool = False) -> tuple[str, ...]:
    """Names of the registered rules, in registration order (``"none"`` first if asked).

    By default only the rules computable from (f, dist, dist_grad) alone, which is what
    the rule benchmarks and the ablations call; ``with_posterior`` adds the rules that
    also need the scorer's posterior (dng), which any scorer-driven caller can run.
    """
    names = tuple(n for n, c in _REGISTRY.items() if with_posterior or not c.needs_posterior)
    return (("none",) if with_none else ()) + names


for _cls in (Positive, Additive, PerpNeg, LDMG, LDMGInflow, DNG):
    register_rule(_cls.name, _cls)
del _cls

# The built-in rules that need no posterior, with "none" (no guidance) first;
# ``rule_names()`` also lists rules registered later.
RULES: tuple[str, ...] = rule_names(with_none=True)


def apply_rule(
    rule: str,
    f: Tensor,
    dist: Tensor,
    dist_grad: Tensor,
    negatives: Negatives = "logsumexp",
    rho: float = 0.5,
    posterior: Tensor | None = None,
) -> Tensor:
    """Dispatch by name with the flat options (any rule but ``none``). Returns g, (B, D).

    The rule object is :meth:`GuidanceRule.from_flat` (``negatives`` reaches the rules that
    take it, ``rho`` likewise); ``posterior`` (B, J) reaches only the rules that need it."""
    return get_rule(rule)(f, dist, dist_grad, negatives, rho, posterior)
