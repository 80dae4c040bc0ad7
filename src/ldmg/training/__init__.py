"""The shared training loop and configs (benchmark-agnostic): :class:`~ldmg.training.loop.Trainer`,
EMA, resumable checkpoints, and the policy / classifier training configs. A benchmark builds
the data (a :class:`~ldmg.training.data.Split`) and calls the loop; the CubeTouch entry
points are ``ldmg.benchmarks.cubetouch.training.recipes.train_policy`` / ``train_classifier``
(``ldmg cubes train``)."""

from ldmg.training.config import TrainClassifierConfig, TrainCommon, TrainPolicyConfig

__all__ = ["TrainClassifierConfig", "TrainCommon", "TrainPolicyConfig"]
