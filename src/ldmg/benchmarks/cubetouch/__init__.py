"""CubeTouch: DynaGuide's four-cube Pymunk benchmark, rebuilt on pymunk 7 / gymnasium 1.x.

Rooms by role: ``sim`` (the gymnasium env, the vector backend, layouts, rendering), ``data``
(the expert, protocols, collection, the store), ``scorers`` (the oracle, the latent path),
``training`` (recipes and ``ldmg cubes train``), ``evaluation`` (rollouts, ``ldmg cubes eval``,
``ldmg cubes reproduce``) and ``figures``. Importing this package registers
``ldmg/CubeTouch-v0`` with gymnasium (only gymnasium is imported for that; pymunk is imported
when the env is made); ``import ldmg`` alone registers nothing.
"""

from __future__ import annotations

ENV_ID = "ldmg/CubeTouch-v0"
ENTRY_POINT = "ldmg.benchmarks.cubetouch.sim.env:CubeTouchEnv"

__all__ = ["ENTRY_POINT", "ENV_ID", "register_envs"]


def register_envs() -> None:
    """Register ``ldmg/CubeTouch-v0`` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point=ENTRY_POINT)


register_envs()
