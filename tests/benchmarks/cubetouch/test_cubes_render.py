"""Offscreen rendering: colours at the right places, image obs = render of the state, and the
fast batched renderer equal to the per-frame PIL one pixel for pixel."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from ldmg.bench.render import episode_frames
from ldmg.benchmarks.cubetouch.sim.constants import CUBE_NAMES, CUBE_RGB, WORLD
from ldmg.benchmarks.cubetouch.sim.env import CubeTouchEnv
from ldmg.benchmarks.cubetouch.sim.layouts import LAYOUTS
from ldmg.benchmarks.cubetouch.sim.render import _draw_cubes, render_batch, render_state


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


def _reference(agent, cubes, angles, size):
    frames = zip(agent, cubes, angles, strict=True)
    return np.stack([render_state(a, c, g, size) for a, c, g in frames])


def _hard_states(rng, n_layouts, per_layout):
    """Random layouts, each with agents anywhere (past the edges too), at the corners, and
    against or over a cube: (N, 2), (N, 4, 2), (N, 4), grouped by layout."""
    agent, cubes, angles = [], [], []
    for _ in range(n_layouts):
        _, xy, ang = LAYOUTS["random"].sample(rng)
        near = xy[rng.integers(4, size=per_layout)] + rng.uniform(-50, 50, (per_layout, 2))
        wide = rng.uniform(-30, 542, (per_layout, 2))
        corner = rng.choice([-7.5, 0.0, 3.3, 508.6, 511.0, 519.9], size=(per_layout, 2))
        pick = rng.integers(3, size=per_layout)[:, None]
        agent.append(np.where(pick == 0, near, np.where(pick == 1, wide, corner)))
        cubes.append(np.broadcast_to(xy, (per_layout, 4, 2)))
        angles.append(np.broadcast_to(ang, (per_layout, 4)))
    return np.concatenate(agent), np.concatenate(cubes), np.concatenate(angles)


@pytest.mark.parametrize("size", [16, 32, 64, 128])
def test_render_batch_is_render_state_pixel_for_pixel(size):
    rng = np.random.default_rng(size)
    # Grouped (many frames per layout), shuffled across groups, and all layouts different.
    agent, cubes, angles = _hard_states(rng, 6, 25)
    order = rng.permutation(len(agent))
    single = _hard_states(rng, 60, 1)
    for a, c, g in [(agent, cubes, angles), (agent[order], cubes[order], angles[order]), single]:
        got = render_batch(a, c, g, size)
        assert got.shape == (len(a), size, size, 3) and got.dtype == np.uint8
        np.testing.assert_array_equal(got, _reference(a, c, g, size))


def test_render_batch_on_episode_frames_and_other_sizes():
    s = episode_frames(400, seed=3)
    agent, cubes, angles = s["agent_pos"], s["cube_pos"], s["cube_angle"]
    assert len(np.unique(cubes.reshape(len(cubes), -1), axis=0)) < len(cubes) / 10
    np.testing.assert_array_equal(
        render_batch(agent, cubes, angles, 32), _reference(agent, cubes, angles, 32)
    )
    # float32 input (as stored) renders as its float64 value; 512 = no reduction; 96 goes
    # frame by frame.
    a32, c32, g32 = (x[:40].astype(np.float32) for x in (agent, cubes, angles))
    np.testing.assert_array_equal(render_batch(a32, c32, g32, 32), _reference(a32, c32, g32, 32))
    a, c, g = _hard_states(np.random.default_rng(5), 3, 8)
    for size in (512, 96):
        np.testing.assert_array_equal(render_batch(a, c, g, size), _reference(a, c, g, size))
    assert render_batch(a[:0], c[:0], g[:0], 32).shape == (0, 32, 32, 3)


def test_cube_boxes_hold_every_cube_pixel():
    rng = np.random.default_rng(7)
    canvas = Image.new("L", (WORLD, WORLD), 0)
    for _ in range(20):
        xy = rng.uniform(-20, 532, (4, 2))
        draw, boxes = _draw_cubes(canvas, xy, rng.uniform(-np.pi, np.pi, 4))
        drawn = np.asarray(canvas).copy()
        for x0, y0, x1, y1 in boxes.tolist():
            drawn[y0 : y1 + 1, x0 : x1 + 1] = 0
            draw.rectangle([x0, y0, x1, y1], fill=0)
        assert not drawn.any()
        assert not np.asarray(canvas).any()  # the canvas is blank again for the next layout
