"""Steer a LeRobot ``DiffusionPolicy`` (:func:`steer`) or flow-matching policy
(:func:`steer_flow`) with any ldmg scorer and rule.

The ``lerobot`` extra (Python >= 3.12) installs LeRobot. Nothing here imports lerobot when
this package is imported: :func:`steer` works on the policy object it is given, and only
:func:`action_unnormalizer` and :func:`load_policy` import lerobot, when called.
:func:`load_scorer` loads a scorer fit on a LeRobotDataset by ``ldmg fit`` (a
:class:`FittedScorer`, which ``steer`` takes). The
integration reuses the method side only (``ldmg.sampler``'s eq. 2, window, rule direction
and renoise).
"""

from ldmg.integrations.lerobot.scorer import FittedScorer, load_scorer
from ldmg.integrations.lerobot.steer import (
    ActionUnitsScorer,
    LeRobotCond,
    Steering,
    action_unnormalizer,
    load_policy,
    steer,
)
from ldmg.integrations.lerobot.steer_flow import FlowSteering, steer_flow

__all__ = [
    "ActionUnitsScorer",
    "FittedScorer",
    "FlowSteering",
    "LeRobotCond",
    "Steering",
    "action_unnormalizer",
    "load_policy",
    "load_scorer",
    "steer",
    "steer_flow",
]
