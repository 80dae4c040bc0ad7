"""The oracle scorer: CubeTouch's guidance geometry computed from the scene, no learned model.

Until the first contact the future of a chunk is known exactly: the env integrates the PD
law ``acc = clip(KP (target - pos) - KD vel, +-ACC_LIMIT)`` per axis, SUBSTEPS substeps of
DT per executed action, from the agent's current position and velocity. :func:`simulate_path`
is that integration in torch (differentiable, float64, the env's operation order), and the
oracle's distances are soft-mins of the signed distance from the agent's disc to each cube's
rotated square (:func:`square_sdf`) along the simulated path (variant ``"path"``) or at its
end (``"endpoint"``). With c_i(p) = (sdf_i(p) - AGENT_RADIUS) / temperature over the N path
points p (one per substep, the start excluded; only the endpoint for ``"endpoint"``), in
eqs. 3 and 4's form:

    d+  = log sum_p exp(-c_target(p))      larger = closer to the target
    d_j = -log sum_p exp(-c_j(p))           small near obstacle j, ~0 at contact

both within log N of the closest approach: -min c_target <= d+ <= -min c_target + log N
and min c_j - log N <= d_j <= min c_j (a d_j below 0 is clamped by the guidance). f and
dist_grad are gradients with respect to the noisy chunk x (B, T, Da), flattened to
(B, T * Da) as every scorer does; the chunk entries after ``n_action_steps`` are not
executed, so in the ``"direct"`` chunk mode their gradient is zero.

The clip (``OracleConfig.clip``) applies to the env's two clamps, the action box [-1, 1] and
the acceleration limit. ``"hard"`` is the env's clamp with its true gradient, which is zero
wherever the clamp saturates (the acceleration saturates whenever the target is more than
10 px ahead of a resting agent): measured with the shipped policy, f is exactly zero in
9-15% of the calls at k >= 50. ``"smooth"`` replaces the clamp by L tanh(v / L): a true
smooth function, but it changes the simulation (the final chunks' paths are 16-30 px, median,
off the env's) and its gradient still dies exponentially far from the target.
``"straight_through"`` (the default) keeps the env's clamp in the forward pass, so values
are exact, and passes the gradient through it as if it were the identity (f is never zero
there). Measurements behind the default: README, "The oracle scorer".

Two ways to score the noisy chunk (``OracleConfig.chunk``): ``"direct"`` simulates x as if
it were clean; ``"x0_hat"`` simulates the denoiser's clean-chunk estimate
x0_hat = (x - sqrt(1 - abar_k) eps) / sqrt(abar_k), eps from the policy's model, with eps
detached (``eps_grad=False``: d x0_hat / d x = 1 / sqrt(abar_k)) or differentiated through
the model (``eps_grad=True``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ldmg.benchmarks.cubetouch.sim.constants import (
    ACC_LIMIT,
    AGENT_RADIUS,
    CUBE_SIZE,
    DT,
    KD,
    KP,
    SUBSTEPS,
    WORLD,
    action_to_px,
)
from ldmg.benchmarks.cubetouch.sim.layouts import Layout, get_layout
from ldmg.scorers import Scores, batched_gradients

VARIANTS = ("path", "endpoint")
CHUNK_MODES = ("direct", "x0_hat")
CLIPS = ("hard", "smooth", "straight_through")
F64 = torch.float64

Denoiser = Callable[[Tensor, Tensor, Any], Tensor]


@dataclass(frozen=True)
class OracleConfig:
    """Settings of the oracle scorer; validated at construction.

    variant:        "path" (soft-min over every substep position) or "endpoint".
    temperature:    px per unit of distance, in (0, 1000]: c = sdf / temperature.
    chunk:          "direct" (score x as if clean) or "x0_hat" (the denoiser's estimate).
    eps_grad:       with "x0_hat", differentiate through eps (True) or detach it (False).
    clip:           "hard", "smooth" or "straight_through"; see the module docstring.
    n_action_steps: executed actions simulated, in [1, 64]; None: the policy's own.
    """

    variant: str = "path"
    temperature: float = 10.0
    chunk: str = "x0_hat"
    eps_grad: bool = False
    clip: str = "straight_through"
    n_action_steps: int | None = None

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        t = self.temperature
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not 0 < t <= 1000:
            raise ValueError(f"temperature must be a number in (0, 1000] px, got {t!r}")
        if self.chunk not in CHUNK_MODES:
            raise ValueError(f"chunk must be one of {CHUNK_MODES}, got {self.chunk!r}")
        if not isinstance(self.eps_grad, bool):
            raise ValueError(f"eps_grad must be True or False, got {self.eps_grad!r}")
        if self.clip not in CLIPS:
            raise ValueError(f"clip must be one of {CLIPS}, got {self.clip!r}")
        n = self.n_action_steps
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 64):
            raise ValueError(f"n_action_steps must be None or an integer in [1, 64], got {n!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def clip(v: Tensor, limit: float, mode: str) -> Tensor:
    """``v`` clamped to [-limit, limit] the ``mode`` way (see the module docstring)."""
    if mode == "hard":
        return v.clamp(-limit, limit)
    if mode == "smooth":
        return limit * torch.tanh(v / limit)
    if mode == "straight_through":
        return v + (v.clamp(-limit, limit) - v).detach()
    raise ValueError(f"clip mode must be one of {CLIPS}, got {mode!r}")


def simulate_path(
    agent_pos: Tensor, agent_vel: Tensor, actions: Tensor, clip_mode: str = "hard"
) -> Tensor:
    """The agent's centre after every substep of executing ``actions``, (B, Ta * SUBSTEPS, 2).

    agent_pos (B, 2) px, agent_vel (B, 2) px/s, actions (B, Ta, 2) in the env's [-1, 1]
    units (clipped to the box, mapped to px targets, as ``CubeTouchEnv.step`` does). The
    substep is the env's: v += clip(KP (target - p) - KD v) DT; p += v DT.
    """
    targets = action_to_px(clip(actions, 1.0, clip_mode))
    pos, vel = agent_pos, agent_vel
    out = []
    for t in range(actions.shape[1]):
        target = targets[:, t]
        for _ in range(SUBSTEPS):
            acc = clip(KP * (target - pos) - KD * vel, ACC_LIMIT, clip_mode)
            vel = vel + acc * DT
            pos = pos + vel * DT
            out.append(pos)
    return torch.stack(out, dim=1)


def simulate_path_values(agent_pos: Tensor, agent_vel: Tensor, actions: Tensor) -> Tensor:
    """:func:`simulate_path`'s values with the straight-through clip, without autograd.

    The same float64 operations in the same order, in numpy (whose elementwise arithmetic
    is IEEE-exact like torch's, so the positions are equal bit for bit, tested), which
    costs a fraction of torch's per-operation overhead at these sizes. Shapes as in
    :func:`simulate_path`; returns a float64 tensor on ``actions``' device.
    """
    a = actions.detach().to(F64).cpu().numpy()
    a = a + (np.clip(a, -1.0, 1.0) - a)  # the straight-through clip's forward value
    targets = 0.5 * (a + 1.0) * WORLD  # action_to_px
    pos = agent_pos.detach().to(F64).cpu().numpy()
    vel = agent_vel.detach().to(F64).cpu().numpy()
    out = np.empty((a.shape[0], a.shape[1] * SUBSTEPS, 2))
    i = 0
    for t in range(a.shape[1]):
        target = targets[:, t]
        for _ in range(SUBSTEPS):
            acc = KP * (target - pos) - KD * vel
            acc = acc + (np.clip(acc, -ACC_LIMIT, ACC_LIMIT) - acc)
            vel = vel + acc * DT
            pos = pos + vel * DT
            out[:, i] = pos
            i += 1
    return torch.from_numpy(out).to(actions.device)


def square_sdf(
    points: Tensor, centre: Tensor, angle: Tensor, half: float = CUBE_SIZE / 2
) -> Tensor:
    """Signed distance (px, negative inside) from points to rotated squares.

    points (B, N, 2); centre (B, C, 2) px; angle (B, C) radians (pymunk's body angle: world
    = R(angle) local). Returns (B, N, C). Differentiable except on a set of measure zero
    (the square's axes of symmetry inside it, the boundary of the corner regions outside).
    """
    d = points[:, :, None, :] - centre[:, None, :, :]  # (B, N, C, 2)
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    qx = (c * d[..., 0] + s * d[..., 1]).abs() - half
    qy = (-s * d[..., 0] + c * d[..., 1]).abs() - half
    ox, oy = qx.clamp_min(0.0), qy.clamp_min(0.0)
    sq = ox * ox + oy * oy
    outside = torch.where(sq > 0, sq.clamp_min(torch.finfo(sq.dtype).tiny).sqrt(), sq)
    inside = torch.maximum(qx, qy).clamp_max(0.0)
    return outside + inside


class OracleScorer:
    """Oracle ``scorer(x, k, cond) -> Scores`` for one batch of scenes (see the module doc).

    agent_pos, agent_vel (B, 2); cube_pos (B, 4, 2) px; cube_angle (B, 4) radians;
    target: cube index of d+; avoid: cube indices of the d_j, in order.
    denoiser and alphas_cumprod (K,) are needed for ``chunk="x0_hat"``.
    """

    def __init__(
        self,
        agent_pos: Tensor,
        agent_vel: Tensor,
        cube_pos: Tensor,
        cube_angle: Tensor,
        target: int,
        avoid: Sequence[int],
        n_action_steps: int,
        config: OracleConfig | None = None,
        denoiser: Denoiser | None = None,
        alphas_cumprod: Tensor | None = None,
    ) -> None:
        self.config = config = config or OracleConfig()
        if config.chunk == "x0_hat" and (denoiser is None or alphas_cumprod is None):
            raise ValueError("chunk='x0_hat' needs a denoiser and alphas_cumprod")
        b = agent_pos.shape[0]
        shapes = {
            "agent_pos": (agent_pos, (b, 2)),
            "agent_vel": (agent_vel, (b, 2)),
            "cube_pos": (cube_pos, (b, 4, 2)),
            "cube_angle": (cube_angle, (b, 4)),
        }
        for name, (t, shape) in shapes.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"{name} must be {shape}, got {tuple(t.shape)}")
        idx = [int(target), *(int(a) for a in avoid)]
        if len(set(idx)) != len(idx) or not all(0 <= i < 4 for i in idx):
            raise ValueError(f"target {target} and avoid {list(avoid)} must be distinct in 0..3")
        self.agent_pos = agent_pos.detach().to(F64)
        self.agent_vel = agent_vel.detach().to(F64)
        self.cube_pos = cube_pos.detach().to(F64)[:, idx]  # target first, then avoid
        self.cube_angle = cube_angle.detach().to(F64)[:, idx]
        self.n_action_steps = int(n_action_steps)
        self.denoiser = denoiser
        self.alphas_cumprod = alphas_cumprod

    def executed(self, chunk: Tensor) -> Tensor:
        """The executed part (B, n_action_steps, 2) of a chunk (B, T, 2); T must cover it."""
        if chunk.shape[1] < self.n_action_steps:
            raise ValueError(
                f"the chunk has {chunk.shape[1]} steps, fewer than n_action_steps "
                f"{self.n_action_steps}"
            )
        return chunk[:, : self.n_action_steps]

    def path(self, chunk: Tensor) -> Tensor:
        """Agent positions (B, n_action_steps * SUBSTEPS, 2) for a clean chunk (B, T, 2)."""
        actions = self.executed(chunk).to(F64)
        return simulate_path(self.agent_pos, self.agent_vel, actions, self.config.clip)

    def distances(self, chunk: Tensor) -> Tensor:
        """(B, 1 + J): d+ then each d_j for a clean chunk (B, T, 2), differentiable."""
        return self.path_distances(self.path(chunk))

    def path_distances(self, p: Tensor) -> Tensor:
        """(B, 1 + J): d+ then each d_j for a simulated path p (B, N, 2), differentiable."""
        if self.config.variant == "endpoint":
            p = p[:, -1:]
        cost = square_sdf(p, self.cube_pos, self.cube_angle) - AGENT_RADIUS
        cost = cost / self.config.temperature  # (B, N, 1 + J)
        d_pos = torch.logsumexp(-cost[..., 0], dim=1)
        d_obs = -torch.logsumexp(-cost[..., 1:], dim=1)
        return torch.cat([d_pos[:, None], d_obs], dim=1)

    def path_distance_gradients(self, p: Tensor) -> Tensor:
        """d(d+, d_1 ... d_J) / d p, (B, 1 + J, N, 2), for a path p (B, N, 2), in one backward.

        Output c reads only cube c's distance, so giving each output its own copy of the
        path separates their gradients: one ordinary backward of the sum replaces C
        vmapped ones (the same elementwise chain per output, several times faster)."""
        b, n = p.shape[:2]
        c = self.cube_pos.shape[1]
        with torch.enable_grad():
            rep = p.detach()[:, None].expand(b, c, n, 2).contiguous().requires_grad_(True)
            pts = rep[:, :, -1:] if self.config.variant == "endpoint" else rep
            m = pts.shape[2]
            sdf = square_sdf(
                pts.reshape(b * c, m, 2),
                self.cube_pos.reshape(b * c, 1, 2),
                self.cube_angle.reshape(b * c, 1),
            ).reshape(b, c, m)
            cost = (sdf - AGENT_RADIUS) / self.config.temperature
            d_pos = torch.logsumexp(-cost[:, 0], dim=1)
            d_obs = -torch.logsumexp(-cost[:, 1:], dim=2)
            (grad,) = torch.autograd.grad(d_pos.sum() + d_obs.sum(), rep)
        return grad

    def clean_estimate(self, x: Tensor, k: Tensor, cond: Any, eps: Tensor | None = None) -> Tensor:
        """The chunk the oracle simulates for noisy x (B, T, Da) at levels k (B,).

        ``eps`` (B, T, Da), the denoiser's output at (x, k, cond) if the caller has it, is
        used instead of a second denoiser call when eps is detached."""
        if self.config.chunk == "direct":
            return x
        assert self.denoiser is not None and self.alphas_cumprod is not None
        abar = self.alphas_cumprod.to(x.device, x.dtype)[k.long()][:, None, None]
        if self.config.eps_grad:
            eps = self.denoiser(x, k, cond)
        elif eps is None:
            with torch.no_grad():
                eps = self.denoiser(x.detach(), k, cond)
        else:
            eps = eps.detach()
        return (x - (1.0 - abar).sqrt() * eps.to(x.dtype)) / abar.sqrt()

    @property
    def linear_gradient(self) -> bool:
        """Whether d(path)/d(x) is the constant linear map of :func:`path_jacobian`.

        True with the straight-through clip (its backward is the unclamped PD law's) and a
        chunk whose derivative in x is a per-row constant ("direct", or "x0_hat" with eps
        detached). Then :meth:`__call__` simulates without autograd and chains the
        distances' gradient along the path through that map: the same gradient as
        differentiating through the 10 * n_action_steps substeps, computed ~10x faster.
        """
        cfg = self.config
        return cfg.clip == "straight_through" and not (cfg.chunk == "x0_hat" and cfg.eps_grad)

    @property
    def takes_eps(self) -> bool:
        """The sampler's eps replaces the oracle's own denoiser call (x0_hat, eps detached)."""
        return self.config.chunk == "x0_hat" and not self.config.eps_grad

    def __call__(self, x: Tensor, k: Tensor, cond: Any, eps: Tensor | None = None) -> Scores:
        if x.shape[0] != self.agent_pos.shape[0]:
            raise ValueError(f"x has {x.shape[0]} rows, the scenes {self.agent_pos.shape[0]}")
        if eps is not None and tuple(eps.shape) != tuple(x.shape):
            raise ValueError(f"eps must have x's shape {tuple(x.shape)}, got {tuple(eps.shape)}")
        if self.linear_gradient:
            return self._linear_call(x, k, cond, eps)
        with torch.enable_grad():
            x = x.detach().requires_grad_(True)
            values = self.distances(self.clean_estimate(x, k, cond, eps))
            grads = batched_gradients(values, x)
        values, grads = values.detach().to(x.dtype), grads.detach().to(x.dtype)
        return Scores(d_pos=values[:, 0], f=grads[:, 0], dist=values[:, 1:], dist_grad=grads[:, 1:])

    def _linear_call(self, x: Tensor, k: Tensor, cond: Any, eps: Tensor | None) -> Scores:
        b, t, da = x.shape
        n = self.n_action_steps
        with torch.no_grad():
            chunk = self.clean_estimate(x.detach(), k, cond, eps)
            p = simulate_path_values(self.agent_pos, self.agent_vel, self.executed(chunk))
            values = self.path_distances(p)  # (B, C)
        grad_p = self.path_distance_gradients(p)  # (B, C, N, 2)
        jac = path_jacobian(n, dtype=F64, device=x.device)  # (N, n)
        grad_a = torch.einsum("bcnd,nt->bctd", grad_p, jac).to(x.dtype)  # d / d chunk
        if self.config.chunk == "x0_hat":  # d x0_hat / d x = 1 / sqrt(abar_k), as autograd has it
            assert self.alphas_cumprod is not None
            abar = self.alphas_cumprod.to(x.device, x.dtype)[k.long()]
            grad_a = grad_a / abar.sqrt()[:, None, None, None]
        grads = x.new_zeros((b, grad_a.shape[1], t, da))
        grads[:, :, :n] = grad_a
        values, grads = values.detach().to(x.dtype), grads.reshape(b, -1, t * da)
        return Scores(d_pos=values[:, 0], f=grads[:, 0], dist=values[:, 1:], dist_grad=grads[:, 1:])


_JACOBIANS: dict[tuple[int, torch.dtype, str], Tensor] = {}


def path_jacobian(
    n_actions: int, dtype: torch.dtype = F64, device: torch.device | str = "cpu"
) -> Tensor:
    """d(position after substep i) / d(action t) of the unclamped PD law, (N, n_actions).

    N = n_actions * SUBSTEPS. Both axes obey the same scalar law and do not interact, so
    one scalar per (substep, action) holds for x and y alike. It is the backward of
    :func:`simulate_path` with the straight-through clip, whatever the state: the
    straight-through clamps pass gradients as the identity, and the rest is linear.
    Computed once per (n_actions, dtype, device), by simulating unit target impulses.
    """
    key = (int(n_actions), dtype, str(device))
    if key not in _JACOBIANS:
        eye = torch.eye(n_actions, dtype=dtype, device=device)
        target = eye * (0.5 * WORLD)  # row t: action t moved by 1 ([-1, 1] units -> px)
        pos = torch.zeros(n_actions, dtype=dtype, device=device)
        vel = torch.zeros_like(pos)
        out = []
        for step in range(n_actions):
            for _ in range(SUBSTEPS):
                acc = KP * (target[:, step] - pos) - KD * vel
                vel = vel + acc * DT
                pos = pos + vel * DT
                out.append(pos)
        _JACOBIANS[key] = torch.stack(out, dim=0)  # (N, n_actions)
    return _JACOBIANS[key]


def _stack(full_states: Sequence[dict], key: str) -> Tensor:
    return torch.stack([torch.as_tensor(s[key], dtype=F64) for s in full_states])


class OracleScorerFactory:
    """``factory(layout, full_states) -> OracleScorer`` for ``run_cell(scorer_factory=...)``.

    policy: the :class:`~ldmg.models.policy.DiffusionPolicy` being guided; its ``denoise``
    and schedule give x0_hat, its ``n_action_steps`` the executed length (unless the config
    sets one, which must then equal ``EvalSettings.n_action_steps``). ``policy`` may be None
    with ``chunk="direct"`` and an explicit ``n_action_steps``.
    """

    def __init__(self, policy: Any = None, config: OracleConfig | None = None) -> None:
        self.config = config = config or OracleConfig()
        if policy is None and config.chunk == "x0_hat":
            raise ValueError("chunk='x0_hat' needs the policy (its denoiser and schedule)")
        n = config.n_action_steps
        if n is None:
            if policy is None:
                raise ValueError("n_action_steps must be set when no policy is given")
            n = int(policy.config.n_action_steps)
        self.policy = policy
        self.n_action_steps = n

    def __call__(self, layout: str | Layout, full_states: Sequence[dict]) -> OracleScorer:
        layout = get_layout(layout)
        denoiser = alphas = None
        if self.policy is not None:
            denoiser = self.policy.denoise
            alphas = self.policy.noise_scheduler.alphas_cumprod
        return OracleScorer(
            _stack(full_states, "agent_pos"),
            _stack(full_states, "agent_vel"),
            _stack(full_states, "cube_pos"),
            _stack(full_states, "cube_angle"),
            layout.target_index,
            layout.avoid_indices,
            self.n_action_steps,
            self.config,
            denoiser,
            alphas,
        )

    @property
    def info(self) -> dict[str, Any]:
        """What results.json should record about this scorer."""
        return {"kind": "oracle", **self.config.to_dict(), "n_action_steps": self.n_action_steps}
