"""Figures on tiny untrained models and synthetic diagnostics: shapes, identities, PNGs."""

import json

import numpy as np
import pytest
import torch

from ldmg.benchmarks.cubetouch import figures
from ldmg.benchmarks.cubetouch.evaluation.field import (
    Scene,
    agent_grid,
    analytic_geometry,
    cube_clearance,
    geometry_vectors,
    guidance_field,
    guidance_fields,
    most_antiparallel,
)
from ldmg.benchmarks.cubetouch.evaluation.rollout import CellResult, EvalSettings, run_cell
from ldmg.benchmarks.cubetouch.sim.constants import AGENT_RADIUS, CUBE_NAMES
from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.policy import DiffusionPolicy, PolicyConfig

FAST = EvalSettings(horizon=6, substeps=1)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Tiny models run fastest on one thread (and a busy shared CPU makes two much slower)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def tiny_models():
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=(8, 16), step_embed_dim=8, n_groups=4)).eval()
    clf = NoisyChunkClassifier(ClassifierConfig(hidden_dim=16, n_layers=1)).eval()
    return policy, clf


@pytest.fixture(scope="module")
def fields(tiny_models):
    policy, clf = tiny_models
    return {
        lay: guidance_fields(policy, clf, lay, settings=FAST, grid=8, k=80, n_noise=2)
        for lay in ("cube_blockade", "diagonal")
    }


def synthetic_cell(layout, method, n=3, seed=0):
    rng = np.random.default_rng(seed)
    trajs = [np.cumsum(rng.normal(0, 5, (20, 2)), axis=0) + 256 for _ in range(n)]
    return CellResult(
        layout=layout,
        method=method,
        runs=n,
        seed=seed,
        outcomes=np.array([0, 1, -1][:n]),
        steps=np.full(n, 19),
        out_of_bounds=np.zeros(n, bool),
        wall_s=0.0,
        outcome_names=CUBE_NAMES,
        trajectories=trajs,
    )


def synthetic_diagnostics(rows=200, j=3, seed=0):
    rng = np.random.default_rng(seed)
    k = rng.choice(np.arange(0, 100, 10), rows)
    return {
        "k": k,
        "f_norm": rng.lognormal(size=rows),
        "fneg_norm": rng.lognormal(size=rows),
        "g_norm": rng.lognormal(size=rows),
        "cos_f_fneg": rng.uniform(-1, 1, rows),
        "dist": rng.uniform(0, 3, (rows, j)),
        "cos_f_n": rng.uniform(-1, 1, (rows, j)),
    }


def assert_png(path):
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_grid_skips_points_on_cubes():
    scene = Scene.nominal("cube_blockade")
    xs, ys, valid = agent_grid(scene, 24)
    assert xs.shape == ys.shape == (24,) and valid.shape == (24, 24)
    assert 0 < (~valid).sum() < 24 * 24 // 4
    gx, gy = np.meshgrid(xs, ys)
    clear = cube_clearance(np.stack([gx.ravel(), gy.ravel()], -1), scene.cube_xy, scene.cube_angle)
    assert np.array_equal(valid.ravel(), clear.min(1) > AGENT_RADIUS)
    # a point at a cube's centre is inside it; one 200 px away is clear
    c = scene.cube_xy[:1]
    assert cube_clearance(c, scene.cube_xy, scene.cube_angle)[0, 0] == 0.0
    d = Scene.draw("diagonal", 3)
    assert d.kind == "draw seed 3" and d.cube_xy.shape == (4, 2)


def test_field_shapes_and_finite(tiny_models, fields):
    policy, clf = tiny_models
    f = fields["cube_blockade"]
    assert set(f) == {"additive", "perp_neg", "ldmg"}
    for fld in f.values():
        g = len(fld.xs)
        assert fld.magnitude.shape == (g, g) and fld.arrow.shape == (g, g, 2)
        assert np.isfinite(fld.magnitude[fld.valid]).all()
        assert np.isfinite(fld.arrow[fld.valid]).all()
        assert np.isnan(fld.magnitude[~fld.valid]).all()
        assert (fld.magnitude[fld.valid] >= 0).all()
        n = int(fld.valid.sum())
        assert fld.points.shape == (n, 2) and fld.scores.f.shape == (2 * n, 32)
        assert fld.n_exec == policy.config.n_action_steps and fld.k == 80
    # one softmax classifier with log-sum-exp negatives: f- is parallel to f (the identity)
    cos = f["additive"].cos_f_fneg[f["additive"].valid]
    assert np.allclose(cos, 1.0, atol=1e-4)
    single = guidance_field(policy, clf, "cube_blockade", "ldmg", FAST, grid=8, k=80, n_noise=2)
    assert np.allclose(single.magnitude, f["ldmg"].magnitude, equal_nan=True)


def test_field_rejects_bad_level(tiny_models):
    policy, clf = tiny_models
    with pytest.raises(ValueError, match="k must be one of"):
        guidance_field(policy, clf, "diagonal", "ldmg", FAST, grid=4, k=55)


def test_geometry_identities(fields):
    s = fields["diagonal"]["ldmg"].scores
    i = most_antiparallel(s, "mean")
    g = geometry_vectors(s.f[i], s.dist[i], s.dist_grad[i], "mean", 0.5, ("r", "g", "y"))
    assert np.allclose(g.additive, g.f + g.fneg, atol=1e-9)
    assert abs(float((g.perp_neg - g.f) @ g.f)) < 1e-9  # Perp-Neg adds only what is ⟂ f
    assert np.allclose(g.f[1], 0.0) and g.f[0] > 0  # e1 is along f
    for key in ("f", "fneg", "additive", "perp_neg"):
        assert g.in_plane[key] == pytest.approx(1.0)
    assert 0 <= g.in_plane["ldmg"] <= 1 + 1e-9
    assert abs(float(g.tangent @ g.normals[g.j_star])) < 1e-9
    a = analytic_geometry()
    assert a.cos_f_fneg < -0.9 and all(v == pytest.approx(1.0) for v in a.in_plane.values())
    # LDMG keeps f's tangential part, stretched, and shrinks its normal part
    n = a.normals[0]
    t = a.f - (a.f @ n) * n
    assert np.linalg.norm(a.ldmg - (a.ldmg @ n) * n) > np.linalg.norm(t)
    assert abs(a.ldmg @ n) < abs(a.f @ n)
    assert np.linalg.norm(a.additive) < 0.3 * np.linalg.norm(a.f)  # near-cancellation


def test_plot_fig2_writes_png(fields, tmp_path):
    cells = [synthetic_cell(lay, m) for lay in fields for m in ("additive", "perp_neg", "ldmg")]
    p = figures.plot_fig2(fields, cells, tmp_path / "fig2.png", dpi=50)
    assert_png(p)


def test_plot_vector_geometry_writes_png(fields, tmp_path):
    s = fields["cube_blockade"]["additive"].scores
    real = geometry_vectors(s.f[0], s.dist[0], s.dist_grad[0], label="real")
    assert_png(
        figures.plot_vector_geometry([analytic_geometry(), real], tmp_path / "g.png", dpi=50)
    )


def test_plot_cancellation_and_load_diagnostics(tmp_path):
    flat = {}
    for m in ("additive", "perp_neg", "ldmg"):
        for col, v in synthetic_diagnostics(seed=len(m)).items():
            flat[f"cube_blockade/{m}/{col}"] = v
    np.savez_compressed(tmp_path / "diagnostics.npz", **flat)
    nested = figures.load_diagnostics(tmp_path / "diagnostics.npz")
    assert set(nested) == {"cube_blockade"} and set(nested["cube_blockade"]) == {
        "additive",
        "perp_neg",
        "ldmg",
    }
    assert_png(figures.plot_cancellation(nested["cube_blockade"], tmp_path / "c.png", dpi=50))
    with pytest.raises(ValueError):
        figures.plot_cancellation({}, tmp_path / "none.png")


def test_toward_shares():
    k = np.array([10, 10, 10, 0])
    calls, mag = figures.toward_shares(k, np.array([-1.0, 3.0, -0.0, 2.0]), np.array([10, 0]))
    assert calls[0] == pytest.approx(1 / 3) and mag[0] == pytest.approx(0.25)
    assert calls[1] == 0 and mag[1] == 0


def test_make_figures_end_to_end(tiny_models, tmp_path):
    policy, clf = tiny_models
    given = run_cell(
        policy,
        clf,
        "diagonal",
        "ldmg",
        2,
        seed=0,
        settings=FAST,
        progress=False,
        record_trajectories=True,
        collect_diagnostics=True,
    )
    paths = figures.make_figures(
        policy,
        clf,
        tmp_path,
        layouts=("diagonal",),
        runs=2,
        settings=FAST,
        cells=[given],
        grid=6,
        k=80,
        n_noise=1,
        dpi=40,
    )
    names = {p.name for p in paths}
    assert {
        "fig2_guidance_field.png",
        "fig1_vector_geometry.png",
        "cancellation_diagonal.png",
        "rollouts_diagonal.gif",
    } <= names
    for p in paths:
        if p.suffix == ".png":
            assert_png(p)
    meta = json.loads((tmp_path / "figures.json").read_text())
    assert meta["trajectory_cells_run_here"] == 2  # ldmg was given; additive, perp_neg ran
    assert meta["field"]["k"] == 80
