"""The guidance field of Fig. 2 and the vector geometry of Fig. 1 (right), as arrays.

Guidance field: the cubes stay fixed (one :class:`Scene`); the agent is placed at every
point of a grid over the arena (points where its disc would overlap a cube are skipped).
For each point the state observation (the same obs twice as the 2-step history) conditions
the policy, which denoises ``n_noise`` seeded Gaussian chunks with its own *unguided*
sampler loop (the evaluation's M same-k repeats, s = 0) down to DDIM level ``k``; the chunk
entering the first denoiser call at level k is x_k. The classifier scorer of the layout
(:func:`ldmg.benchmarks.cubetouch.evaluation.rollout.make_scorer`) gives f, d_j and grad d_j at
(x_k, k), and each
rule gives g (B, 32) -> (B, 16, 2). Noise seed i is the same for every grid point (common
random numbers, so the field varies with the agent's position only).

Everything here is plain numpy / torch; the plots are in
:mod:`ldmg.benchmarks.cubetouch.evaluation.figures`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ldmg.benchmarks.cubetouch.evaluation.rollout import EvalSettings, make_scorer
from ldmg.benchmarks.cubetouch.sim.constants import (
    AGENT_MARGIN,
    AGENT_RADIUS,
    CUBE_NAMES,
    CUBE_SIZE,
    WORLD,
)
from ldmg.benchmarks.cubetouch.sim.env import state_obs
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.guidance import apply_rule, cosine, ldmg, negative_flow
from ldmg.sampler import GuidedDDIMSampler
from ldmg.scorers import Scores

__all__ = [
    "FIELD_METHODS",
    "GeometryVectors",
    "GuidanceField",
    "Scene",
    "agent_grid",
    "analytic_geometry",
    "geometry_vectors",
    "guidance_field",
    "guidance_fields",
    "most_antiparallel",
    "noisy_chunks",
]

FIELD_METHODS = ("additive", "perp_neg", "ldmg")


# ----------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class Scene:
    """One concrete placement of the cubes of a layout (px, y down; radians).

    ``agent_xy`` (2,) is the agent's start in this placement (the field moves the agent over
    a grid; it is only drawn); ``cube_xy`` (4, 2) and ``cube_angle`` (4,) in CUBE_NAMES order.
    ``kind``: "nominal" (the layout's jitter-free positions, angle 0) or "draw seed N".
    """

    layout: Layout
    agent_xy: np.ndarray
    cube_xy: np.ndarray
    cube_angle: np.ndarray
    kind: str = "nominal"

    @classmethod
    def nominal(cls, layout: str | Layout) -> Scene:
        """The layout's nominal positions (the centres of its jitter ranges), cubes unrotated.
        For a random-placement layout (no nominal positions) this is ``draw(layout, 0)``."""
        lay = get_layout(layout)
        if lay.random_placement:
            return cls.draw(lay, 0)
        cubes = np.array([c.xy for c in lay.cubes], dtype=np.float64)
        return cls(lay, np.array(lay.agent.xy, np.float64), cubes, np.zeros(4), "nominal")

    @classmethod
    def draw(cls, layout: str | Layout, seed: int) -> Scene:
        """One start state drawn from the layout with ``np.random.default_rng(seed)``."""
        lay = get_layout(layout)
        agent, cubes, angles = lay.sample(np.random.default_rng(seed))
        return cls(lay, agent, cubes, angles, f"draw seed {seed}")

    def full_state(self, agent_xy: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """A state for ``CubeTouchEnv.set_full_state`` / ``run_cell(start_states=...)``."""
        a = self.agent_xy if agent_xy is None else np.asarray(agent_xy, np.float64)
        return {
            "agent_pos": a.copy(),
            "agent_vel": np.zeros(2),
            "cube_pos": self.cube_xy.copy(),
            "cube_angle": self.cube_angle.copy(),
        }


def as_scene(scene: Scene | Layout | str) -> Scene:
    """A :class:`Scene` as is; a layout (or its name / file) becomes its nominal scene."""
    return scene if isinstance(scene, Scene) else Scene.nominal(scene)


def cube_clearance(points: np.ndarray, cube_xy: np.ndarray, cube_angle: np.ndarray) -> np.ndarray:
    """Euclidean distance (N, 4) from points (N, 2) to each rotated cube (0 inside), px."""
    d = points[:, None, :] - cube_xy[None, :, :]  # (N, 4, 2)
    c, s = np.cos(cube_angle), np.sin(cube_angle)
    # local = R(-angle) d (the cube's corners are centre + R(angle) local, see render.py)
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    q = np.stack([np.abs(lx), np.abs(ly)], axis=-1) - CUBE_SIZE / 2.0
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1)


def agent_grid(scene: Scene, grid: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The field's grid: ``xs`` (G,), ``ys`` (G,) px (from the agent margin to the far one)
    and ``valid`` (G, G) [row = y, col = x], False where the agent's disc would overlap a
    cube (an episode would already have ended there)."""
    if not 2 <= int(grid) <= 256:
        raise ValueError(f"grid must be in [2, 256], got {grid}")
    xs = np.linspace(AGENT_MARGIN, WORLD - AGENT_MARGIN, int(grid))
    ys = xs.copy()
    gx, gy = np.meshgrid(xs, ys)  # (G, G), row = y
    pts = np.stack([gx.ravel(), gy.ravel()], axis=-1)
    clear = cube_clearance(pts, scene.cube_xy, scene.cube_angle).min(axis=1)
    return xs, ys, (clear > AGENT_RADIUS).reshape(gx.shape)


# ----------------------------------------------------------------------------- the field


@dataclass
class GuidanceField:
    """One rule's guidance field over one scene.

    xs, ys: (G,) grid coordinates, px; valid: (G, G) bool (row = y, col = x).
    magnitude: (G, G) mean over the noise seeds of |g| (the full 32-d norm); NaN where
        not valid.
    arrow: (G, G, 2) mean over the seeds of the mean over the executed steps (the first
        n_action_steps rows of the chunk) of g's (x, y) components; action units, same
        axes as the scene (x right, y down); NaN where not valid.
    f_norm, fneg_norm, cos_f_fneg: (G, G) seed means of |f|, |f-| and cos(f, f-) (f- with
        the settings' negatives).
    k, n_noise, n_exec, negatives: how it was computed. scores: the raw Scores of the
    valid points, (S * N) rows ordered seed-major; ``points`` (N, 2) px of those points.
    """

    scene: Scene
    method: str
    xs: np.ndarray
    ys: np.ndarray
    valid: np.ndarray
    magnitude: np.ndarray
    arrow: np.ndarray
    f_norm: np.ndarray
    fneg_norm: np.ndarray
    cos_f_fneg: np.ndarray
    k: int
    n_noise: int
    n_exec: int
    negatives: str
    scores: Scores | None = None
    points: np.ndarray | None = None


def _check_k(sampler: GuidedDDIMSampler, k: int) -> None:
    if int(k) not in sampler.timesteps:
        raise ValueError(f"k must be one of the sampler's DDIM timesteps {sampler.timesteps}")


@torch.no_grad()
def noisy_chunks(
    policy: Any,
    obs: Tensor,
    k: int,
    settings: EvalSettings | None = None,
    n_noise: int = 2,
    seed: int = 0,
) -> Tensor:
    """x_k for every observation and noise seed: (S * N, T, Da), seed-major.

    obs: (N, To, 10). Runs the policy's unguided loop (``settings.guidance("none")``: the M
    repeats per level with s = 0, as the rollouts' sampler does) from the timestep 90 down to
    level ``k`` and returns the sample that enters the first denoiser call at k. Noise seed
    i draws one (T, Da) Gaussian shared by all N observations.
    """
    settings = settings or EvalSettings()
    sampler = GuidedDDIMSampler(policy.config.schedule, settings.guidance("none"))
    _check_k(sampler, k)
    if n_noise < 1:
        raise ValueError(f"n_noise must be >= 1, got {n_noise}")
    n = obs.shape[0]
    t_len, da = policy.config.horizon, policy.config.action_dim
    gen = torch.Generator().manual_seed(int(seed))
    noise = torch.randn((n_noise, 1, t_len, da), generator=gen)
    x = noise.expand(n_noise, n, t_len, da).reshape(n_noise * n, t_len, da).clone()
    cond = policy.make_cond(obs.repeat(n_noise, 1, 1))
    out = sampler.sample(policy.denoise, cond, x.shape, generator=gen, x_init=x, end_k=int(k))
    return out.actions


def guidance_fields(
    policy: Any,
    classifier: torch.nn.Module,
    scene: Scene | Layout | str,
    methods: Sequence[str] = FIELD_METHODS,
    settings: EvalSettings | None = None,
    grid: int = 24,
    k: int = 50,
    n_noise: int = 2,
    seed: int = 0,
) -> dict[str, GuidanceField]:
    """The fields of several rules on one scene, sharing x_k and the scores (see the
    module docstring). Returns method -> :class:`GuidanceField` with (G, G) maps."""
    settings = settings or EvalSettings()
    scene = as_scene(scene)
    xs, ys, valid = agent_grid(scene, grid)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx[valid], gy[valid]], axis=-1)  # (N, 2)
    n = len(pts)
    o = state_obs(pts, np.broadcast_to(scene.cube_xy, (n, 4, 2)))  # (N, 10)
    obs = torch.from_numpy(np.stack([o, o], axis=1))  # (N, 2, 10): history = obs twice
    x = noisy_chunks(policy, obs, k, settings, n_noise, seed)
    scorer = make_scorer(classifier, scene.layout)
    cond = {"obs": obs.repeat(n_noise, 1, 1)}
    kb = torch.full((x.shape[0],), int(k), dtype=torch.long)
    s = scorer(x, kb, cond)
    n_exec = settings.n_action_steps or policy.config.n_action_steps
    fneg = negative_flow(s.dist, s.dist_grad, settings.negatives)

    def grid_map(v: np.ndarray) -> np.ndarray:
        """(S * N, ...) per-sample values -> seed mean on the (G, G) grid, NaN off-grid."""
        m = v.reshape(n_noise, n, *v.shape[1:]).mean(axis=0)
        out = np.full((*valid.shape, *v.shape[1:]), np.nan)
        out[valid] = m
        return out

    common = {
        "f_norm": grid_map(s.f.norm(dim=-1).numpy()),
        "fneg_norm": grid_map(fneg.norm(dim=-1).numpy()),
        "cos_f_fneg": grid_map(cosine(s.f, fneg).numpy()),
    }
    out: dict[str, GuidanceField] = {}
    for m in methods:
        g = apply_rule(m, s.f, s.dist, s.dist_grad, settings.negatives, settings.rho)
        g3 = g.reshape(x.shape)
        out[m] = GuidanceField(
            scene=scene,
            method=m,
            xs=xs,
            ys=ys,
            valid=valid,
            magnitude=grid_map(g.norm(dim=-1).numpy()),
            arrow=grid_map(g3[:, :n_exec].mean(dim=1).numpy()),
            k=int(k),
            n_noise=int(n_noise),
            n_exec=int(n_exec),
            negatives=settings.negatives,
            scores=s,
            points=pts,
            **common,
        )
    return out


def guidance_field(
    policy: Any,
    classifier: torch.nn.Module,
    scene: Scene | Layout | str,
    method: str,
    settings: EvalSettings | None = None,
    grid: int = 24,
    k: int = 50,
    n_noise: int = 2,
    seed: int = 0,
) -> GuidanceField:
    """One rule's field on a scene (a :class:`Scene`, or a layout: its nominal scene).

    Returns a :class:`GuidanceField`: ``magnitude`` (G, G), ``arrow`` (G, G, 2), ``valid``
    (G, G); see the module docstring for exactly how it is computed.
    """
    return guidance_fields(policy, classifier, scene, (method,), settings, grid, k, n_noise, seed)[
        method
    ]


# ----------------------------------------------------------------------------- geometry


@dataclass
class GeometryVectors:
    """The rules' vectors at one point, in 2-D coordinates of the plane span(f, f-).

    The in-plane orthonormal basis is e1 = f / |f| and e2 = the part of f- orthogonal to f
    (normalised; if f- is parallel to f, the part of the nearest obstacle's normal instead).
    f, fneg, additive and perp_neg lie in that plane exactly (their coordinates are exact).
    ldmg (M f) and the obstacle normals n_j generally do not: they are orthogonally
    projected, and ``in_plane[name]`` is the share |P v| / |v| of each that the plane holds.
    ``tangent`` is the in-plane unit vector orthogonal to the projected normal of obstacle
    ``j_star`` (the nearest, smallest d_j), turned to the side f points to.
    """

    label: str
    f: np.ndarray
    fneg: np.ndarray
    additive: np.ndarray
    perp_neg: np.ndarray
    ldmg: np.ndarray
    normals: np.ndarray
    tangent: np.ndarray
    j_star: int
    obstacle_names: tuple[str, ...]
    in_plane: dict[str, float]
    cos_f_fneg: float
    negatives: str
    dim: int
    dist: np.ndarray


def _unit_np(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.zeros_like(v)


def geometry_vectors(
    f: Tensor | np.ndarray,
    dist: Tensor | np.ndarray,
    dist_grad: Tensor | np.ndarray,
    negatives: str = "mean",
    rho: float = 0.5,
    obstacle_names: Sequence[str] | None = None,
    label: str = "",
) -> GeometryVectors:
    """Project one sample's f (D,), f-, the three rules' g and the normals onto span(f, f-).

    dist: (J,), dist_grad: (J, D). The rules are :mod:`ldmg.guidance`'s own (``negatives``
    picks f-'s weighting; LDMG does not use f-). See :class:`GeometryVectors`.
    """
    f_t = torch.as_tensor(np.asarray(f, np.float64))[None]
    d_t = torch.as_tensor(np.asarray(dist, np.float64))[None]
    g_t = torch.as_tensor(np.asarray(dist_grad, np.float64))[None]
    fneg = negative_flow(d_t, g_t, negatives)  # type: ignore[arg-type]
    full = {
        "f": f_t[0].numpy(),
        "fneg": fneg[0].numpy(),
        "additive": apply_rule("additive", f_t, d_t, g_t, negatives, rho)[0].numpy(),
        "perp_neg": apply_rule("perp_neg", f_t, d_t, g_t, negatives, rho)[0].numpy(),
        "ldmg": ldmg(f_t, d_t, g_t, rho)[0].numpy(),
    }
    dist_np = d_t[0].numpy()
    grads = g_t[0].numpy()
    j_star = int(np.argmin(dist_np))
    e1 = _unit_np(full["f"])
    if not np.any(e1):
        raise ValueError("f is zero: no plane to draw")
    e2 = None
    for cand in (full["fneg"], grads[j_star], *grads):
        r = cand - (cand @ e1) * e1
        if np.linalg.norm(r) > 1e-9 * max(np.linalg.norm(cand), 1e-300):
            e2 = _unit_np(r)
            break
    if e2 is None:  # every vector is parallel to f (D = 1, or degenerate): any orthogonal one
        e2 = np.zeros_like(e1)
        e2[int(np.argmin(np.abs(e1)))] = 1.0
        e2 = _unit_np(e2 - (e2 @ e1) * e1)
    basis = np.stack([e1, e2])  # (2, D)

    def proj(v: np.ndarray) -> np.ndarray:
        return basis @ v

    def share(v: np.ndarray) -> float:
        nv = float(np.linalg.norm(v))
        return float(np.linalg.norm(proj(v)) / nv) if nv > 0 else 1.0

    normals_full = np.stack([_unit_np(gj) for gj in grads])  # (J, D)
    normals = normals_full @ basis.T  # (J, 2)
    n_star = normals[j_star]
    tangent = np.array([-n_star[1], n_star[0]])
    tangent = _unit_np(tangent)
    if tangent @ proj(full["f"]) < 0:
        tangent = -tangent
    names = (
        tuple(obstacle_names)
        if obstacle_names is not None
        else tuple(f"obstacle {j}" for j in range(len(dist_np)))
    )
    in_plane = {name: share(v) for name, v in full.items()}
    in_plane.update({f"n_{names[j]}": share(normals_full[j]) for j in range(len(names))})
    nf, nm = np.linalg.norm(full["f"]), np.linalg.norm(full["fneg"])
    cos = float(full["f"] @ full["fneg"] / (nf * nm)) if nf > 0 and nm > 0 else 0.0
    return GeometryVectors(
        label=label,
        f=proj(full["f"]),
        fneg=proj(full["fneg"]),
        additive=proj(full["additive"]),
        perp_neg=proj(full["perp_neg"]),
        ldmg=proj(full["ldmg"]),
        normals=normals,
        tangent=tangent,
        j_star=j_star,
        obstacle_names=names,
        in_plane=in_plane,
        cos_f_fneg=cos,
        negatives=negatives,
        dim=int(f_t.shape[1]),
        dist=dist_np,
    )


def analytic_geometry(rho: float = 0.5) -> GeometryVectors:
    """A 2-D example with one obstacle right on the way: f = (1, 0) toward the goal, the
    obstacle's distance gradient pointing back at the agent and slightly aside,
    grad d = 1.1 * unit(-1, 0.25) at d = 0.3, so f- = grad d (J = 1: both weightings agree)
    is nearly anti-parallel to f. Everything lies in the plane (exact)."""
    n = np.array([-1.0, 0.25]) / math.hypot(1.0, 0.25)
    return geometry_vectors(
        np.array([1.0, 0.0]),
        np.array([0.3]),
        (1.1 * n)[None],
        negatives="mean",
        rho=rho,
        obstacle_names=("obstacle",),
        label="analytic 2-D example (one obstacle, d = 0.3)",
    )


def most_antiparallel(scores: Scores, negatives: str = "mean") -> int:
    """Index of the sample whose cos(f, f-) (f- with ``negatives``) is most negative."""
    fneg = negative_flow(scores.dist, scores.dist_grad, negatives)  # type: ignore[arg-type]
    cos = cosine(scores.f, fneg)
    ok = (scores.f.norm(dim=-1) > 0) & (fneg.norm(dim=-1) > 0)
    cos = torch.where(ok, cos, torch.full_like(cos, 2.0))
    return int(torch.argmin(cos))


def cube_names_of(layout: Layout) -> tuple[str, ...]:
    """The obstacle names of a layout, in the scorer's order."""
    return tuple(CUBE_NAMES[i] for i in layout.avoid_indices)
