"""Offscreen rendering: colours at the right places, image obs = render of the state."""

from __future__ import annotations

import numpy as np

from ldmg.cubes.constants import CUBE_NAMES, CUBE_RGB
from ldmg.cubes.env import CubeTouchEnv
from ldmg.cubes.layouts import LAYOUTS
from ldmg.cubes.render import render_batch, render_state


def test_each_cube_colour_at_its_position():
    rng = np.random.default_rng(0)
    for _ in range(5):
        agent, cubes, angles = LAYOUTS["random"].sample(rng)
        img = render_state(agent, cubes, angles, 128)
        assert img.shape == (128, 128, 3) and img.dtype == np.uint8
        for i, name in enumerate(CUBE_NAMES):
            x, y = (cubes[i] / 4).astype(int)
            patch = img[y - 1 : y + 2, x - 1 : x + 2].reshape(-1, 3).astype(int)
            assert np.abs(patch - np.array(CUBE_RGB[name])).max() <= 2, name
        ax, ay = (agent / 4).astype(int)
        assert img[ay, ax].max() <= 2  # black agent
        # Away from everything: white.
        free = np.ones((128, 128), bool)
        for p in np.vstack([agent, cubes]):
            yy, xx = np.ogrid[:128, :128]
            free &= (xx - p[0] / 4) ** 2 + (yy - p[1] / 4) ** 2 > 10**2
        assert np.all(img[free] == 255)


def test_env_image_is_render_of_state():
    env = CubeTouchEnv(obs_mode="both", layout="diagonal")
    obs, _ = env.reset(seed=4)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.0, 0.0]))
    s = env.get_full_state()
    np.testing.assert_array_equal(
        obs["image"], render_state(s["agent_pos"], s["cube_pos"], s["cube_angle"])
    )
    batch = render_batch(s["agent_pos"][None], s["cube_pos"][None], s["cube_angle"][None], 64)
    assert batch.shape == (1, 64, 64, 3)
    small = CubeTouchEnv(obs_mode="image", image_size=96)
    assert small.reset(seed=0)[0].shape == (96, 96, 3)
