"""Scorers fit on a LeRobotDataset (``ldmg fit``), loaded by one call and steered with.

    scorer = load_scorer("runs/scorer")           # a FittedScorer
    scorer.check_policy(policy)                   # one-line ValueError on a shape mismatch
    with steer(policy, scorer, GuidanceConfig(rule="ldmg")):
        action = policy.select_action(obs)

A scorer directory holds ``scorer.json`` (what was fit on what: the observation keys and
their normalisation, the chunk, the outcome classes, the conditions; the sha256 of every
weights file) and the models as :mod:`ldmg.models.io` checkpoints (safetensors + JSON +
sha256): ``model/`` the noise-aware outcome classifier or h_theta, ``phi/`` the image
autoencoder (``--phi image``), ``conditions.safetensors`` (h_theta's condition latents and
phi's standardiser). Loading never unpickles anything.

The scorer works in the space the steered policy's UNet sees: LeRobot's *normalised* action
chunk x (B, horizon, Da) (no unnormalisation needed) and the :class:`LeRobotCond`'s
``global_cond``, whose last observation step holds the normalised ``observation.state``
first and ``observation.environment_state`` last (LeRobot's
``DiffusionModel._prepare_global_conditioning``). It was fit on the dataset's columns
normalised with the dataset's statistics (the ones ``lerobot-train`` gives the policy).

- ``kind == "classifier"``: the classifier scorer (d+ = log p(target), d_j = -log p(avoid
  class j)) of a :class:`ldmg.models.classifier.NoisyChunkClassifier` on (observation,
  noisy chunk, k).
- ``kind == "dynamics"``: :class:`ldmg.LatentDynamicsScorer` with h_theta
  (:class:`ldmg.models.dynamics.LatentDynamics`) on z_t = phi(o_t): ``phi "state"`` the
  named state features (from the cond), ``"policy"`` the steered policy's own per-step
  observation encoding (the cond's last step, whole), ``"image"`` the autoencoder on a
  camera image, which the caller hands over with :meth:`FittedScorer.observe` before the
  chunk is sampled (the cond holds no raw image).

Conditions: positives and one avoid set per obstacle, chosen at fit time by outcome label
(``--target``, ``--avoid``) or by (episode, frame); :meth:`FittedScorer.with_conditions`
picks other labels later (e.g. per evaluation layout).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import Tensor

from ldmg.integrations.lerobot.steer import LeRobotCond
from ldmg.models.classifier import NoisyChunkClassifier
from ldmg.models.config import check_int
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics
from ldmg.models.encoder import ConvAutoencoder, StandardizedLatent
from ldmg.models.io import file_sha256, load_checkpoint, register_model_kind
from ldmg.scorers import ClassifierScorer, LatentDynamicsScorer, Scores

FORMAT = "ldmg-lerobot-scorer"
VERSION = 1
SCORER_JSON = "scorer.json"
CONDITIONS = "conditions.safetensors"
STATE_KEY = "observation.state"
ENV_KEY = "observation.environment_state"
PHIS = ("state", "policy", "image")
DYNAMICS_KIND = "latent_dynamics"  # the same kind the CubeTouch latent path registers
IMAGE_PHI_KIND = "lerobot_image_phi"


@dataclass(frozen=True)
class ImagePhiConfig:
    """The image phi of ``ldmg fit dynamics --phi image``: the project's convolutional
    autoencoder on (S, S) RGB frames, latent Z, first-stage width."""

    image_size: int = 32
    latent_dim: int = 32
    width: int = 16

    def __post_init__(self) -> None:
        check_int("latent_dim", self.latent_dim, 1, 4096)
        check_int("width", self.width, 4, 512)


class ImagePhi(StandardizedLatent):
    """phi(image) = standardised autoencoder latent; images (B, 3, S, S) uint8 or in [0, 255]."""

    def __init__(self, config: ImagePhiConfig | None = None) -> None:
        config = config or ImagePhiConfig()
        super().__init__(config.latent_dim)
        self.config = config
        self.autoencoder = ConvAutoencoder(config.image_size, config.latent_dim, config.width)

    def raw(self, x: Tensor) -> Tensor:
        return self.autoencoder.encode(x.float() / 255.0)

    def reconstruction_loss(self, images: Tensor) -> Tensor:
        x = images.float() / 255.0
        return (self.autoencoder.reconstruct(x) - x).pow(2).mean()


def register_kinds() -> None:
    """Let :mod:`ldmg.models.io` save and load the fitted scorers' models (idempotent)."""
    register_model_kind(DYNAMICS_KIND, DynamicsConfig, LatentDynamics)
    register_model_kind(IMAGE_PHI_KIND, ImagePhiConfig, ImagePhi)


register_kinds()


def obs_slices(meta: dict[str, Any], per_step: int) -> list[slice]:
    """Where the scorer's observation keys sit in one step of a policy's global_cond of
    width ``per_step``: observation.state first, observation.environment_state last."""
    out = []
    for key, dim in zip(meta["obs_keys"], meta["obs_dims"], strict=True):
        if key == STATE_KEY:
            out.append(slice(0, dim))
        elif key == ENV_KEY:
            out.append(slice(per_step - dim, per_step))
        else:  # fit refuses other keys; a hand-edited scorer.json is caught here
            raise ValueError(f"obs key {key!r}: only {STATE_KEY} and {ENV_KEY} are read from cond")
    return out


class FittedScorer:
    """A scorer fit by ``ldmg fit`` (see the module docstring); ``scorer(x, k, cond)``."""

    reads_lerobot_cond = True  # scores LeRobot's normalised chunk, reads its LeRobotCond

    def __init__(
        self,
        meta: dict[str, Any],
        model: Any,
        phi: ImagePhi | None = None,
        tensors: dict[str, Tensor] | None = None,
        target: Any = None,
        avoid: Sequence[Any] | None = None,
        directory: Path | None = None,
    ) -> None:
        self.meta = meta
        self.kind = meta["kind"]
        self.model = model
        self.phi = phi
        self.tensors = tensors or {}
        self.directory = directory
        self.classes = list(meta.get("classes") or [])
        self.target = meta["target"] if target is None else target
        self.avoid = list(meta["avoid"] if avoid is None else avoid)
        self._z: Tensor | None = None
        self._inner = self._build()

    # -- conditions -----------------------------------------------------------------------
    def _label_index(self, value: Any) -> int:
        if value not in self.classes:
            raise ValueError(f"label {value!r} is not one of the scorer's classes {self.classes}")
        return self.classes.index(value)

    def with_conditions(self, target: Any, avoid: Sequence[Any]) -> FittedScorer:
        """The same models with another target label and avoid labels (one set each)."""
        return FittedScorer(
            self.meta, self.model, self.phi, self.tensors, target, list(avoid), self.directory
        )

    def _condition_sets(self) -> tuple[Tensor, list[Tensor]]:
        t = self.tensors
        if self.meta.get("conditions_by") == "frames" and self.target is None:
            n = int(self.meta["n_avoid_sets"])
            return t["positives"], [t[f"avoid_{j}"] for j in range(n)]
        pos = t[f"label_{self._label_index(self.target)}"]
        return pos, [t[f"label_{self._label_index(a)}"] for a in self.avoid]

    def _build(self) -> Any:
        if self.kind == "classifier":
            model = self.model

            def classify(x: Tensor, k: Tensor, cond: Any) -> Tensor:
                return model(self.observation(cond), x, k)

            target = self._label_index(self.target)
            return ClassifierScorer(classify, target, [self._label_index(a) for a in self.avoid])
        positives, obstacles = self._condition_sets()
        return LatentDynamicsScorer(
            self.model,
            positives,
            obstacles,
            encoder=self.latent,
            sigma=float(self.meta["sigma"]),
            metric=self.meta.get("metric", "squared"),
        )

    # -- inputs ---------------------------------------------------------------------------
    def observation(self, cond: Any) -> Tensor:
        """The scorer's (normalised) observation of the latest step, (B, D), from a
        :class:`LeRobotCond` (or a tensor given as is)."""
        if not isinstance(cond, LeRobotCond):
            return torch.as_tensor(cond).float()
        b = cond.global_cond.shape[0]
        last = cond.global_cond.reshape(b, cond.n_obs_steps, -1)[:, -1]
        return torch.cat([last[:, s] for s in obs_slices(self.meta, last.shape[1])], dim=-1)

    def observe(self, images: Tensor) -> None:
        """``--phi image``: the latest camera frames (B, 3, S, S) (uint8 or in [0, 255], or
        (B, S, S, 3)), encoded now for the chunks sampled until the next call."""
        if self.phi is None:
            raise ValueError("observe(): only a --phi image scorer reads images")
        images = torch.as_tensor(images)
        if images.ndim == 4 and images.shape[-1] == 3 and images.shape[1] != 3:
            images = images.permute(0, 3, 1, 2)
        with torch.no_grad():
            self._z = self.phi(images)

    def latent(self, cond: Any) -> Tensor:
        """z_t = phi(o_t), (B, Z), standardised as at fit time."""
        phi = self.meta["phi"]["kind"]
        if phi == "image":
            if self._z is None:
                raise ValueError("a --phi image scorer needs observe(images) before sampling")
            return self._z
        if phi == "policy":
            b = cond.global_cond.shape[0]
            raw = cond.global_cond.reshape(b, cond.n_obs_steps, -1)[:, -1]
        else:
            raw = self.observation(cond)
        return (raw.float() - self.tensors["phi_mean"]) / self.tensors["phi_scale"]

    def __call__(self, x: Tensor, k: Tensor, cond: Any) -> Scores:
        want = (int(self.meta["horizon"]), int(self.meta["action_dim"]))
        if tuple(x.shape[1:]) != want:
            raise ValueError(
                f"the chunk has shape (horizon, action_dim) {tuple(x.shape[1:])}, "
                f"the scorer was fit on {want}"
            )
        return self._inner(x, k, cond)

    # -- checks ---------------------------------------------------------------------------
    def check_policy(self, policy: Any) -> None:
        """A ValueError of one line naming the shape unless ``policy`` (a LeRobot
        DiffusionPolicy) samples the chunk and sees the observations this scorer was fit on."""
        cfg = policy.config
        got = (int(cfg.horizon), int(cfg.action_feature.shape[0]))
        want = (int(self.meta["horizon"]), int(self.meta["action_dim"]))
        if got != want:
            raise ValueError(
                f"the policy samples (horizon, action_dim) {got}, the scorer scores {want}"
            )
        shapes = {
            STATE_KEY: getattr(cfg.robot_state_feature, "shape", None),
            ENV_KEY: getattr(cfg.env_state_feature, "shape", None),
        }
        for key, dim in zip(self.meta["obs_keys"], self.meta["obs_dims"], strict=True):
            have = shapes.get(key)
            if have is None or tuple(have) != (dim,):
                raise ValueError(
                    f"{key}: the policy's shape is {None if have is None else tuple(have)}, "
                    f"the scorer was fit on ({dim},)"
                )
        modes = {
            str(k): str(getattr(v, "value", v)).lower()
            for k, v in cfg.normalization_mapping.items()
        }
        for key, mode in self.meta["normalization"].items():
            kind = {STATE_KEY: "STATE", ENV_KEY: "ENV", "action": "ACTION"}.get(key)
            have_mode = modes.get(kind, "identity") if kind else None
            if kind and have_mode != mode:
                raise ValueError(
                    f"{key}: the policy normalises it {have_mode}, the scorer was fit {mode}"
                )
        sched = self.meta.get("schedule", {})
        for name in ("num_train_timesteps", "beta_schedule"):
            if name in sched and getattr(cfg, name, None) != sched[name]:
                raise ValueError(
                    f"{name}: the policy's is {getattr(cfg, name, None)!r}, the scorer's noise "
                    f"levels follow {sched[name]!r}"
                )

    @property
    def info(self) -> dict[str, Any]:
        """What results.json records about the scorer."""
        return {
            "kind": f"fitted_{self.kind}",
            "name": None if self.directory is None else self.directory.name,
            "sha256": self.meta.get("sha256"),
            "dataset": self.meta.get("dataset"),
            "label_key": self.meta.get("label_key"),
            "target": self.target,
            "avoid": self.avoid,
            "phi": self.meta.get("phi"),
        }


def is_scorer_dir(path: str | Path) -> bool:
    """Whether ``path`` holds a fitted scorer (``scorer.json``)."""
    return (Path(path) / SCORER_JSON).is_file()


def load_scorer(directory: str | Path) -> FittedScorer:
    """The fitted scorer in ``directory`` (``ldmg fit classifier|dynamics --out DIR``); every
    file checked against the sha256 ``scorer.json`` records. A ValueError of one line when it
    is not one or a file is damaged."""
    directory = Path(directory)
    path = directory / SCORER_JSON
    if not path.is_file():
        raise ValueError(f"not a fitted scorer directory (no {SCORER_JSON}): {directory}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise ValueError(f"{path}: not an {FORMAT} v{VERSION} file")
    for name, sha in meta.get("files_sha256", {}).items():
        f = directory / name
        if not f.is_file():
            raise ValueError(f"fitted scorer file missing: {f}")
        if file_sha256(f) != sha:
            raise ValueError(f"fitted scorer file damaged: {f} does not match its sha256")
    kind = "classifier" if meta["kind"] == "classifier" else DYNAMICS_KIND
    model = load_checkpoint(directory / "model", kind)
    if meta["kind"] == "classifier" and not isinstance(model, NoisyChunkClassifier):
        raise ValueError(f"{directory / 'model'}: not a classifier")
    phi = None
    if meta["kind"] == "dynamics" and meta["phi"]["kind"] == "image":
        loaded = load_checkpoint(directory / "phi", IMAGE_PHI_KIND)
        if not isinstance(loaded, ImagePhi):
            raise ValueError(f"{directory / 'phi'}: not an image phi")
        phi = loaded
    tensors = {}
    if (directory / CONDITIONS).is_file():
        tensors = load_file(str(directory / CONDITIONS))
    return FittedScorer(meta, model, phi, tensors, directory=directory)
