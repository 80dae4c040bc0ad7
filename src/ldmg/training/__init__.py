"""Training of the base policy and the classifier (``ldmg train ...``)."""

from ldmg.training.config import TrainClassifierConfig, TrainPolicyConfig
from ldmg.training.train import train_classifier, train_policy

__all__ = ["TrainClassifierConfig", "TrainPolicyConfig", "train_classifier", "train_policy"]
