"""The frozen observation encoder phi of the latent-dynamics path (DynaGuide's phi).

Two kinds, one module (:class:`ObservationEncoder`, configured by :class:`EncoderConfig`):

- ``phi="image"``: a small convolutional autoencoder (the shared
  :class:`ldmg.models.encoder.ConvAutoencoder`) on the scene rendered from the state
  with :func:`ldmg.benchmarks.cubetouch.sim.render.render_batch` at ``image_size`` x ``image_size``
  (default
  32: a cube is 2.5 px, the agent disc 2.5 px across, both antialiased). Trained
  self-supervised (pixel reconstruction, no outcome labels); its bottleneck is the latent.
- ``phi="state"``: the env's normalised state observation (agent xy, the four cube xy, each
  (p / 512 - 0.5) 2), the cheap ablation. Nothing is trained.

Either way the latent is *standardised* after fitting: phi(o) = (raw(o) - mean) / scale with
``mean`` the per-dimension mean and ``scale`` the RMS norm of the centred raw latents over
the training frames, so that E ||phi(o)||^2 = 1 and two random frames are at squared distance
about 2 whatever the encoder. ``sigma`` (eq. 1) then has the same meaning for every phi.

``encode_states(states)`` is the entry point everything else uses: full states (``agent_pos``
(B, 2), ``cube_pos`` (B, 4, 2), ``cube_angle`` (B, 4), px and radians, as
``CubeTouchEnv.get_full_state`` or ``CubeDataset.full_state`` give) -> phi (B, Z), no grad.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ldmg.models.config import check_choice, check_float, check_int
from ldmg.models.encoder import ConvAutoencoder, StandardizedLatent, check_image_size

PHIS = ("image", "state")
STATE_DIM = 10  # agent xy + four cube xy (the env's state observation)


@dataclass(frozen=True)
class EncoderConfig:
    """phi: "image" (autoencoder on rendered frames) or "state" (normalised state).

    image_size: render resolution (a power of two, 16..128); latent_dim: Z (must be 10 for
    "state"); width: channels of the first conv stage (doubling to at most 4 x width);
    fg_weight: reconstruction weight of non-white pixels relative to the white background
    (1: plain MSE; the default 4 stresses the agent and the cubes, which cover about 3% of
    a frame; computed from the image itself, so the objective stays label-free).
    """

    phi: str = "image"
    image_size: int = 32
    latent_dim: int = 32
    width: int = 16
    fg_weight: float = 4.0

    def __post_init__(self) -> None:
        check_choice("phi", self.phi, PHIS)
        check_image_size("image_size", self.image_size)
        check_int("latent_dim", self.latent_dim, 1, 4096)
        if self.phi == "state" and self.latent_dim != STATE_DIM:
            raise ValueError(
                f"latent_dim must be {STATE_DIM} for phi='state' (the state observation), "
                f"got {self.latent_dim}"
            )
        check_int("width", self.width, 4, 512)
        check_float("fg_weight", self.fg_weight, 1.0, 1000.0)


def _render_part(args: tuple) -> np.ndarray:
    from ldmg.benchmarks.cubetouch.sim.render import render_batch

    agent, cubes, angles, size = args
    return render_batch(agent, cubes, angles, size).transpose(0, 3, 1, 2)


def render_frames(
    agent_xy: np.ndarray,
    cube_xy: np.ndarray,
    cube_angle: np.ndarray,
    size: int,
    workers: int = 1,
) -> np.ndarray:
    """:func:`ldmg.benchmarks.cubetouch.sim.render.render_batch` as channel-first uint8 (B, 3, S,
    S), split over
    ``workers`` forked processes when there are enough frames (Linux; else serial)."""
    n = len(agent_xy)
    if workers <= 1 or n < 256 or "fork" not in mp.get_all_start_methods():
        return np.ascontiguousarray(_render_part((agent_xy, cube_xy, cube_angle, size)))
    bounds = np.linspace(0, n, 4 * workers + 1).astype(int)
    jobs = [
        (agent_xy[a:b], cube_xy[a:b], cube_angle[a:b], size)
        for a, b in itertools.pairwise(bounds)
        if b > a
    ]
    with mp.get_context("fork").Pool(workers) as pool:
        return np.ascontiguousarray(np.concatenate(pool.map(_render_part, jobs)))


class ObservationEncoder(StandardizedLatent):
    """phi, see the module docstring. Inputs by kind: "image" takes (B, 3, S, S) images
    (uint8 or float in [0, 255]); "state" takes (B, 10) state observations."""

    def __init__(self, config: EncoderConfig | None = None) -> None:
        config = config or EncoderConfig()
        super().__init__(config.latent_dim)
        self.config = config
        if config.phi == "image":
            self.autoencoder = ConvAutoencoder(config.image_size, config.latent_dim, config.width)

    # -- inputs ---------------------------------------------------------------------------
    def preprocess(self, states: Mapping[str, np.ndarray], workers: int = 1) -> Tensor:
        """Full states (B, ...) -> this encoder's input: rendered uint8 images (B, 3, S, S)
        (in ``workers`` processes) or the (B, 10) float32 state observation."""
        agent = np.asarray(states["agent_pos"], np.float64).reshape(-1, 2)
        cubes = np.asarray(states["cube_pos"], np.float64).reshape(-1, 4, 2)
        if self.config.phi == "state":
            from ldmg.benchmarks.cubetouch.sim.env import state_obs

            return torch.from_numpy(state_obs(agent, cubes))
        angles = np.asarray(states["cube_angle"], np.float64).reshape(-1, 4)
        img = render_frames(agent, cubes, angles, self.config.image_size, workers)
        return torch.from_numpy(img)

    # -- latents --------------------------------------------------------------------------
    def raw(self, x: Tensor) -> Tensor:
        """The unstandardised latent (B, Z)."""
        if self.config.phi == "state":
            return x.float()
        return self.autoencoder.encode(x.float() / 255.0)

    @torch.no_grad()
    def encode_states(
        self, states: Mapping[str, np.ndarray], batch: int = 2048, workers: int = 1
    ) -> Tensor:
        """phi of full states (B, ...) -> (B, Z) float32, no grad (renders for "image")."""
        n = len(np.asarray(states["agent_pos"]).reshape(-1, 2))
        out = []
        for s in range(0, n, batch):
            part = {k: np.asarray(v)[s : s + batch] for k, v in states.items()}
            out.append(self(self.preprocess(part, workers)))
        return torch.cat(out) if out else torch.zeros(0, self.latent_dim)

    # -- training (image) -----------------------------------------------------------------
    def reconstruction_loss(self, images: Tensor) -> Tensor:
        """Weighted MSE of the autoencoder's reconstruction of ``images`` (B, 3, S, S) in
        [0, 255]; non-white pixels weigh ``fg_weight``."""
        if self.config.phi != "image":
            raise ValueError("only phi='image' has a reconstruction loss")
        x = images.float() / 255.0
        err = (self.autoencoder.reconstruct(x) - x).pow(2)
        if self.config.fg_weight == 1.0:
            return err.mean()
        fg = (x < 0.98).any(dim=1, keepdim=True).to(x.dtype)
        w = 1.0 + (self.config.fg_weight - 1.0) * fg
        return (err * w).sum() / (w.sum() * x.shape[1])

    @torch.no_grad()
    def reconstruct(self, images: Tensor) -> Tensor:
        """Reconstructions in [0, 1] (B, 3, S, S) of ``images`` in [0, 255]."""
        x = images.float() / 255.0
        return torch.sigmoid(self.autoencoder.decode(self.autoencoder.encode(x)))
