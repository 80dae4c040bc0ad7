"""Static-camera RGB frames of CALVIN's table D from stored states (no physics step).

:class:`StaticRenderer` owns one pybullet DIRECT client with the scene loaded. For each
frame it sets the state an observation records, the 7 arm joints and the two fingers
(``robot_obs``: half the gripper width each), the door, drawer, button and switch joints and
the lightbulb's and LED's colours (``scene_obs``), and renders CALVIN's static camera
(:data:`ldmg.benchmarks.calvin.sim.env.STATIC_CAMERA`) with the TinyRenderer at ``size`` x ``size``.
The
frame is a function of the observation alone (the same state renders the same pixels, in any
client), so the play data, the guidance sets and the evaluation's scorer all render through
it. ``render_obs`` takes the policy's 21-D observations
(:func:`ldmg.benchmarks.calvin.data.windows.policy_obs`).

``ldmg bench calvin-render --sizes 32 48 64 84 --frames 40`` measures the CPU
time of a
frame per size (``process_time``; states of the fixed start with the arm joints jittered).
"""

from __future__ import annotations

import numpy as np

from ldmg.benchmarks.calvin.sim.scene import ARTICULATIONS, load_scene

__all__ = ["LIGHT_COLORS", "StaticRenderer"]

# (off, on) RGBA of the lightbulb and the LED, as
# :class:`ldmg.benchmarks.calvin.sim.env.CalvinTableEnv`
LIGHT_COLORS = {
    "light_link": ((0.9, 0.9, 0.9, 1.0), (1.0, 0.9, 0.1, 1.0)),
    "led_link": ((0.9, 0.9, 0.9, 1.0), (0.1, 0.9, 0.1, 1.0)),
}


class StaticRenderer:
    """Renders (3, size, size) uint8 frames of stored states (see the module doc)."""

    def __init__(self, size: int = 64, source: str = "primitives", data_dir: str | None = None):
        import pybullet as p

        if not 8 <= int(size) <= 1024:
            raise ValueError(f"size: expected 8..1024, got {size}")
        self.size = int(size)
        self._p = p
        self._cid = p.connect(p.DIRECT)
        self.scene = load_scene(p, self._cid, source, data_dir)
        from ldmg.benchmarks.calvin.sim.env import STATIC_CAMERA

        cam = STATIC_CAMERA
        self._view = p.computeViewMatrix(
            cam["eye"], cam["target"], (0, 0, 1), physicsClientId=self._cid
        )
        self._proj = p.computeProjectionMatrixFOV(
            cam["fov"], 1.0, 0.01, 10.0, physicsClientId=self._cid
        )
        self._lights: dict[str, int] = {}

    def set_state(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> None:
        """Put the scene in the state of one observation (robot_obs (15,), scene_obs (6,))."""
        p, sc, cid = self._p, self.scene, self._cid
        r = np.asarray(robot_obs, np.float64)
        s = np.asarray(scene_obs, np.float64)
        for j, q in zip(sc.arm, r[7:14], strict=True):
            p.resetJointState(sc.robot, j, float(q), 0.0, physicsClientId=cid)
        for f in sc.fingers:
            p.resetJointState(sc.robot, f, float(r[6]) / 2.0, 0.0, physicsClientId=cid)
        for name, q in zip(ARTICULATIONS, s[:4], strict=True):
            p.resetJointState(sc.table, sc.joints[name], float(q), 0.0, physicsClientId=cid)
        for (link, colors), on in zip(LIGHT_COLORS.items(), s[4:6] > 0.5, strict=True):
            if self._lights.get(link) != int(on):
                p.changeVisualShape(
                    sc.table, sc.links[link], rgbaColor=colors[int(on)], physicsClientId=cid
                )
                self._lights[link] = int(on)

    def frame(self) -> np.ndarray:
        """The static camera's image of the current state, (3, size, size) uint8."""
        p, n = self._p, self.size
        img = p.getCameraImage(
            n,
            n,
            self._view,
            self._proj,
            renderer=p.ER_TINY_RENDERER,
            flags=p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self._cid,
        )
        rgb = np.asarray(img[2], np.uint8).reshape(n, n, 4)[..., :3]
        return np.ascontiguousarray(rgb.transpose(2, 0, 1))

    def render(self, robot_obs: np.ndarray, scene_obs: np.ndarray) -> np.ndarray:
        """Frames (B, 3, size, size) uint8 of B states (robot_obs (B, 15), scene_obs (B, 6))."""
        r = np.asarray(robot_obs, np.float64).reshape(-1, 15)
        s = np.asarray(scene_obs, np.float64).reshape(-1, 6)
        if len(r) != len(s):
            raise ValueError(f"robot_obs has {len(r)} rows, scene_obs {len(s)}")
        out = np.empty((len(r), 3, self.size, self.size), np.uint8)
        for i in range(len(r)):
            self.set_state(r[i], s[i])
            out[i] = self.frame()
        return out

    def render_obs(self, obs: np.ndarray) -> np.ndarray:
        """Frames (B, 3, size, size) of policy observations (B, 21) (robot_obs then
        scene_obs; the roll wrap of ``policy_obs`` does not matter, joints are rendered)."""
        obs = np.asarray(obs, np.float64).reshape(-1, 21)
        return self.render(obs[:, :15], obs[:, 15:21])

    def close(self) -> None:
        if getattr(self, "_cid", None) is not None:
            self._p.disconnect(physicsClientId=self._cid)
            self._cid = None
