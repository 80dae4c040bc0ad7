"""CALVIN's task oracle on the articulation state (calvin_env's ``new_playtable_tasks``).

The state is ``scene_obs`` (6,): door, drawer, button, switch joint values (m) and the
lightbulb and LED logical states (0/1). A task is done once, relative to the episode's first
state: the door moved by more than 0.15 (``move_slider_left`` for +, ``move_slider_right``
for -), the drawer by more than 0.12 (``open_drawer`` / ``close_drawer``), or a light went
from off to on or on to off. An episode ends at its first completed task; its outcome is that
task's name, or ``none`` if the horizon passes without one.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DOOR_THRESHOLD",
    "DRAWER_THRESHOLD",
    "NONE",
    "OUTCOMES",
    "SCENE_KEYS",
    "TASKS",
    "completed_tasks",
    "first_task",
]

SCENE_KEYS = ("door", "drawer", "button", "switch", "lightbulb", "led")
DOOR_THRESHOLD = 0.15
DRAWER_THRESHOLD = 0.12
TASKS = (
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
    "turn_on_led",
    "turn_off_led",
)
NONE = "none"
OUTCOMES = (*TASKS, NONE)


def completed_tasks(start: np.ndarray, now: np.ndarray) -> list[str]:
    """The tasks done between the scene states ``start`` and ``now`` (each (6,), in
    :data:`SCENE_KEYS` order), in :data:`TASKS` order."""
    start = np.asarray(start, np.float64)
    now = np.asarray(now, np.float64)
    if start.shape != (6,) or now.shape != (6,):
        raise ValueError(f"scene states: expected shape (6,), got {start.shape} and {now.shape}")
    d_door, d_drawer = now[0] - start[0], now[1] - start[1]
    bulb0, bulb1 = start[4] > 0.5, now[4] > 0.5
    led0, led1 = start[5] > 0.5, now[5] > 0.5
    done = {
        "move_slider_left": d_door > DOOR_THRESHOLD,
        "move_slider_right": d_door < -DOOR_THRESHOLD,
        "open_drawer": d_drawer > DRAWER_THRESHOLD,
        "close_drawer": d_drawer < -DRAWER_THRESHOLD,
        "turn_on_lightbulb": not bulb0 and bulb1,
        "turn_off_lightbulb": bulb0 and not bulb1,
        "turn_on_led": not led0 and led1,
        "turn_off_led": led0 and not led1,
    }
    return [t for t in TASKS if done[t]]


def first_task(start: np.ndarray, now: np.ndarray) -> str | None:
    """The first of :func:`completed_tasks` (None when no task is done)."""
    tasks = completed_tasks(start, now)
    return tasks[0] if tasks else None
