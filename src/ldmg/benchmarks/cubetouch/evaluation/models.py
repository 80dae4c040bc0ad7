"""Loading the CubeTouch evaluation's models (the shipped checkpoints by default)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ldmg.models.io import (
    default_classifier_path,
    default_policy_path,
    load_classifier,
    load_policy,
)


def load_any_policy(policy: str | Path | None) -> Any:
    """The evaluation policy a ``--policy`` value names: a checkpoint directory of the
    project's policy (None: the shipped one) or ``lerobot:DIR``, a LeRobot DiffusionPolicy
    checkpoint (:mod:`ldmg.integrations.lerobot.eval_policy`, which imports lerobot)."""
    if policy is not None and str(policy).startswith("lerobot:"):
        from ldmg.integrations.lerobot.eval_policy import load_lerobot_policy

        return load_lerobot_policy(policy)
    return load_policy(policy or default_policy_path())


def load_models(policy: Path | None, classifier: Path | None) -> tuple[Any, Any, dict]:
    """(policy, classifier, checkpoint info for results.json); None = the shipped one;
    ``--policy lerobot:DIR``: a LeRobot checkpoint (see :func:`load_any_policy`)."""
    pol = load_any_policy(policy)
    clf = load_classifier(classifier or default_classifier_path())
    info = {"policy": pol.checkpoint, "classifier": clf.checkpoint}
    return pol, clf, json.loads(json.dumps(info, default=str))
