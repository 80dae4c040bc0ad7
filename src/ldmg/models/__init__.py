"""Networks of ldmg: the base diffusion policy, the noise-augmented classifier, and their
checkpoint I/O (safetensors + JSON, never pickle)."""

from ldmg.models.classifier import ClassifierConfig, NoisyChunkClassifier
from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
    save_checkpoint,
)
from ldmg.models.policy import DiffusionPolicy, PolicyConfig

__all__ = [
    "ClassifierConfig",
    "DiffusionPolicy",
    "NoisyChunkClassifier",
    "PolicyConfig",
    "default_classifier_path",
    "default_policy_path",
    "load_classifier",
    "load_policy",
    "save_checkpoint",
]
