"""CALVIN's table D (Mees et al., RA-L 2022) rebuilt on pybullet: the benchmark of the
paper's Sec. III.B, a package of its own beside :mod:`ldmg.cubes`.

Submodules: :mod:`~ldmg.calvin.scene` (the two geometry sources: the project's rebuild from
primitives and CALVIN's own files), :mod:`~ldmg.calvin.env` (the gymnasium env),
:mod:`~ldmg.calvin.oracle` (CALVIN's task oracle), :mod:`~ldmg.calvin.skills` (scripted IK
skills), :mod:`~ldmg.calvin.collect` (``ldmg calvin collect``), :mod:`~ldmg.calvin.compare`
(the geometry comparison of the two sources), :mod:`~ldmg.calvin.data` (training windows,
the policy's observation and the scene-state phi), :mod:`~ldmg.calvin.train` (``ldmg calvin
train policy|dynamics``), :mod:`~ldmg.calvin.evaluation` (the batch env, the guidance sets,
the latent scorer, one cell) and :mod:`~ldmg.calvin.cli_eval` (``ldmg calvin
eval|reproduce``: Table II, Fig. 3). Importing this package registers
``ldmg/CalvinTable-v0`` with gymnasium (pybullet is imported when the env is made).
"""

from __future__ import annotations

ENV_ID = "ldmg/CalvinTable-v0"
ENTRY_POINT = "ldmg.calvin.env:CalvinTableEnv"

__all__ = ["ENTRY_POINT", "ENV_ID", "register_envs"]


def register_envs() -> None:
    """Register ``ldmg/CalvinTable-v0`` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=None)


register_envs()
