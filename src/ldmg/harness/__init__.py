"""The benchmark-agnostic harness: rollouts of a policy in a batch of environments
(:mod:`~ldmg.harness.runner`), cell results and their statistics
(:mod:`~ldmg.harness.results`, :mod:`~ldmg.harness.stats`), the resumable, shardable cell
runner (:mod:`~ldmg.harness.cells`), executors (:mod:`~ldmg.harness.executors`), the
benchmark registry and the CLI conventions (:mod:`~ldmg.harness.cli`).

It imports the method side (``ldmg.guidance``, ``ldmg.sampler``, ``ldmg.scorers``) and no
benchmark; benchmarks (``ldmg.benchmarks.cubetouch``, ...) import it.
"""

from ldmg.harness.results import CellResult, environment_info, write_results
from ldmg.harness.runner import BatchEnv, BatchStep, run_episodes
from ldmg.harness.stats import pct, wilson_interval

__all__ = [
    "BatchEnv",
    "BatchStep",
    "CellResult",
    "environment_info",
    "pct",
    "run_episodes",
    "wilson_interval",
    "write_results",
]
