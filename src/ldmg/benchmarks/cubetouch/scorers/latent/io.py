"""Checkpoints of the latent path, in the project's format (:mod:`ldmg.models.io`): a directory
with ``model.safetensors`` and ``config.json`` (kind, typed config, ``extra``), never pickled.

Two kinds: ``latent_encoder`` (:class:`ObservationEncoder`) and ``latent_dynamics``
(:class:`LatentDynamics`). A dynamics checkpoint records in ``extra["encoder"]`` the sha256 of
the encoder whose latents it was trained on; :func:`load_latent_models` refuses a mismatch.

Shipped checkpoints live in ``ldmg/assets/checkpoints/latent/``: ``encoder_<phi>`` and
``dynamics_<phi>_<variant>`` (phi: image | state; variant: endpoint | path).
"""

from __future__ import annotations

from pathlib import Path

from torch import nn

from ldmg.benchmarks.cubetouch.scorers.latent.encoder import PHIS, EncoderConfig, ObservationEncoder
from ldmg.models import io as _mio
from ldmg.models.dynamics import DynamicsConfig, LatentDynamics

VARIANTS = ("endpoint", "path")
ENCODER_KIND = "latent_encoder"
DYNAMICS_KIND = "latent_dynamics"
LATENT_CHECKPOINTS = _mio.default_policy_path().parent / "latent"


def register_kinds() -> None:
    """Make ``ldmg.models.io.save_checkpoint`` (and so the shared training loop) accept the
    latent configs (idempotent)."""
    _mio.register_model_kind(ENCODER_KIND, EncoderConfig, ObservationEncoder)
    _mio.register_model_kind(DYNAMICS_KIND, DynamicsConfig, LatentDynamics)


register_kinds()


def save_latent_checkpoint(
    directory: str | Path, model: nn.Module, config, extra: dict | None = None
) -> Path:
    """:func:`ldmg.models.io.save_checkpoint` for the latent kinds."""
    return _mio.save_checkpoint(directory, model, config, extra)


def load_encoder(directory: str | Path) -> ObservationEncoder:
    """An eval-mode, frozen encoder. Refuses checkpoints whose latent standardiser was never
    fitted (a training run's ``state/``: use its ``model/``)."""
    model = _mio.load_checkpoint(directory, ENCODER_KIND)
    if not model.checkpoint["extra"].get("standardizer"):
        raise ValueError(
            f"{directory}: the encoder's latent standardiser was not fitted (this looks like a "
            "training run's state/ directory; use the run's model/ directory)"
        )
    return model


def load_dynamics(directory: str | Path) -> LatentDynamics:
    """An eval-mode, frozen dynamics model."""
    return _mio.load_checkpoint(directory, DYNAMICS_KIND)


def default_encoder_path(phi: str = "image") -> Path:
    if phi not in PHIS:
        raise ValueError(f"phi must be one of {PHIS}, got {phi!r}")
    return LATENT_CHECKPOINTS / f"encoder_{phi}"


def default_dynamics_path(phi: str = "image", variant: str = "endpoint") -> Path:
    if phi not in PHIS:
        raise ValueError(f"phi must be one of {PHIS}, got {phi!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    return LATENT_CHECKPOINTS / f"dynamics_{phi}_{variant}"


def load_latent_models(
    encoder: str | Path | None = None,
    dynamics: str | Path | None = None,
    phi: str = "image",
    variant: str = "endpoint",
) -> tuple[ObservationEncoder, LatentDynamics]:
    """The encoder and dynamics model (default: the shipped pair for ``phi`` and
    ``variant``), checked to belong together."""
    enc_dir = Path(encoder) if encoder is not None else default_encoder_path(phi)
    dyn_dir = Path(dynamics) if dynamics is not None else default_dynamics_path(phi, variant)
    for d, what in ((enc_dir, "encoder"), (dyn_dir, "dynamics")):
        if not (d / _mio.CONFIG).is_file():
            raise FileNotFoundError(
                f"no latent {what} checkpoint at {d} (train one with `python -m "
                "ldmg.benchmarks.cubetouch.training.latent`, see docs/latent.md)"
            )
    enc, dyn = load_encoder(enc_dir), load_dynamics(dyn_dir)
    want = dyn.checkpoint["extra"].get("encoder", {}).get("sha256")
    if want != enc.checkpoint["sha256"]:
        raise ValueError(
            f"{dyn_dir} was trained on the latents of encoder sha256 {want}, but {enc_dir} "
            f"has {enc.checkpoint['sha256']}"
        )
    if dyn.config.latent_dim != enc.latent_dim:
        raise ValueError(
            f"latent sizes differ: encoder {enc.latent_dim}, dynamics {dyn.config.latent_dim}"
        )
    return enc, dyn
