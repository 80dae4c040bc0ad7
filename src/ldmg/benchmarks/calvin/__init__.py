"""CALVIN's table D (Mees et al., RA-L 2022) rebuilt on pybullet: the benchmark of the
paper's Sec. III.B.

Rooms by role: ``sim`` (the scene, the gymnasium env, the renderer, skills, task success),
``data`` (play collection, windows, frames, guidance sets), ``models`` (the image phi),
``training`` (``ldmg calvin train``), ``evaluation`` (Table II, Fig. 3: ``ldmg calvin
eval|reproduce``) and ``figures``. Importing this package registers ``ldmg/CalvinTable-v0``
with gymnasium (pybullet is imported when the env is made).
"""

from __future__ import annotations

ENV_ID = "ldmg/CalvinTable-v0"
ENTRY_POINT = "ldmg.benchmarks.calvin.sim.env:CalvinTableEnv"

__all__ = ["ENTRY_POINT", "ENV_ID", "register_envs"]


def register_envs() -> None:
    """Register ``ldmg/CalvinTable-v0`` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=None)


register_envs()
