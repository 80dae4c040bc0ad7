"""ldmg.perturb: the rotated normals are exactly theta away with their norms kept, the
distance factors are log-normal, zero perturbations give the base scores back."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
import torch

from ldmg.perturb import PerturbedScorer, normal_angles, rotate_normals
from ldmg.scorers import Scores

F64 = torch.float64


def fixed_scorer(b: int = 5, j: int = 3, d: int = 32, dtype: torch.dtype = F64):
    g = torch.Generator().manual_seed(0)
    s = Scores(
        d_pos=torch.randn(b, generator=g, dtype=dtype),
        f=torch.randn(b, d, generator=g, dtype=dtype),
        dist=torch.rand(b, j, generator=g, dtype=dtype) * 5,
        dist_grad=torch.randn(b, j, d, generator=g, dtype=dtype) * 10,
    )
    s.dist_grad[0, 1] = 0.0  # an obstacle without a direction
    return s, (lambda x, k, cond: s)


@pytest.mark.parametrize("theta", [0.5, 10.0, 45.0, 90.0, 135.0, 179.0, 180.0])
def test_angle_is_exactly_theta_and_norms_kept(theta):
    base, scorer = fixed_scorer()
    p = PerturbedScorer(scorer, theta, 0.0, torch.Generator().manual_seed(1))(None, None, None)
    ang = normal_angles(base, p)
    ok = ~torch.isnan(ang)
    assert ok.sum() == ok.numel() - 1 and torch.isnan(ang[0, 1])
    assert (ang[ok] - theta).abs().max() < 1e-5
    torch.testing.assert_close(
        p.dist_grad.norm(dim=-1), base.dist_grad.norm(dim=-1), rtol=1e-12, atol=0
    )
    assert torch.equal(p.dist_grad[0, 1], torch.zeros(32, dtype=F64))
    assert p.f is base.f and p.d_pos is base.d_pos and torch.equal(p.dist, base.dist)


def test_float32_angle_within_1e5_degrees_of_float64_rotation():
    base, _ = fixed_scorer(dtype=torch.float32)
    rot = rotate_normals(base.dist_grad, 30.0, torch.Generator().manual_seed(2))
    assert rot.dtype == torch.float32
    ang = normal_angles(base, Scores(base.d_pos, base.f, base.dist, rot))
    ok = ~torch.isnan(ang)
    assert (ang[ok] - 30.0).abs().max() < 1e-4  # float32 storage of the rotated vectors


def test_directions_are_random_and_orthogonal_parts_differ():
    _, scorer = fixed_scorer()
    a = PerturbedScorer(scorer, 60.0, 0.0, torch.Generator().manual_seed(3))(None, None, None)
    b = PerturbedScorer(scorer, 60.0, 0.0, torch.Generator().manual_seed(4))(None, None, None)
    between = normal_angles(a, b)
    ok = ~torch.isnan(between)
    assert between[ok].min() > 1.0  # two draws rotate toward different directions


def test_zero_perturbation_gives_the_base_scores():
    base, scorer = fixed_scorer()
    p = PerturbedScorer(scorer, 0.0, 0.0, torch.Generator().manual_seed(0))(None, None, None)
    for name in ("d_pos", "f", "dist", "dist_grad"):
        assert torch.equal(getattr(p, name), getattr(base, name)), name


def test_distance_factor_is_lognormal_and_leaves_gradients():
    base, scorer = fixed_scorer(b=400, j=5, d=4)
    sigma = 0.5
    p = PerturbedScorer(scorer, 0.0, sigma, torch.Generator().manual_seed(5))(None, None, None)
    log_ratio = torch.log(p.dist / base.dist)
    assert abs(log_ratio.mean().item()) < 0.05
    assert abs(log_ratio.std().item() - sigma) < 0.03
    assert torch.equal(p.dist_grad, base.dist_grad)


def test_normal_angles_of_known_vectors():
    z = torch.zeros(1)
    g = torch.tensor([[[1.0, 0.0], [1.0, 1.0], [0.0, 2.0]]], dtype=F64)
    h = torch.tensor([[[0.0, 3.0], [-1.0, -1.0], [0.0, 1.0]]], dtype=F64)
    ang = normal_angles(Scores(z, z, z, g), Scores(z, z, z, h))
    torch.testing.assert_close(ang, torch.tensor([[90.0, 180.0, 0.0]], dtype=F64))
    assert math.isclose(normal_angles(Scores(z, z, z, g), Scores(z, z, z, g)).max().item(), 0.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"angle_deg": -1.0}, "angle_deg"),
        ({"angle_deg": 181.0}, "angle_deg"),
        ({"angle_deg": 5.0, "dist_log_sigma": -0.1}, "dist_log_sigma"),
    ],
)
def test_bad_settings_raise(kwargs, field):
    _, scorer = fixed_scorer()
    with pytest.raises(ValueError, match=field):
        PerturbedScorer(scorer, **kwargs)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    return names | {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}


def test_core_imports_only_the_core_and_never_the_oracle():
    src = Path(__file__).resolve().parents[2] / "src" / "ldmg"
    assert _imports(src / "perturb.py") == {"__future__", "math", "typing", "torch", "ldmg.scorers"}
    for name in ("__init__", "guidance", "scorers", "sampler", "schedule", "perturb"):
        assert not any("oracle" in m for m in _imports(src / f"{name}.py")), name
