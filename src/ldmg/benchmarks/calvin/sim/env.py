"""``ldmg/CalvinTable-v0``: CALVIN's table D with the Franka Panda on pybullet (DIRECT mode).

Control at 30 Hz over 240 Hz physics (8 substeps). An action (7,) in [-1, 1] is CALVIN's
relative end-effector command: TCP position x 0.02 m, TCP Euler angles x 0.05 rad, gripper
(> 0 open, <= 0 close); the target pose is turned into arm joint targets by pybullet's IK
with the nullspace at the initial joints (max joint force 200).

Observations (a dict): ``robot_obs`` (15,) = TCP position (3), TCP Euler angles (3), gripper
width (1), the 7 arm joints, the last gripper action (+-1); ``scene_obs`` (6,) = door,
drawer, button, switch joint values and the lightbulb and LED states (see
:mod:`ldmg.benchmarks.calvin.sim.tasks`). The episode terminates at its first completed task
(``info["outcome"]``) and is truncated at ``horizon`` steps (outcome ``none``).

The button is held toward 0 by a weak position motor (force 4) and toggles the LED when it
passes the middle of its range going down; the switch is held by a velocity motor (force 4)
and the lightbulb is on while the switch is past the middle of its range. The door and the
drawer are held by velocity motors of force :attr:`EnvConfig.slide_friction` (friction).

``reset(options=...)`` accepts ``robot_joints`` (7,), ``scene_obs`` (6,) (the joint values;
the lightbulb follows the switch, the LED is taken as given) and ``horizon``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ldmg.benchmarks.calvin.sim.scene import (
    ARTICULATIONS,
    GRIPPER_OPEN,
    INITIAL_JOINTS,
    JOINT_RANGES,
    MAX_JOINT_FORCE,
    SOURCES,
    landmarks,
    load_scene,
)
from ldmg.benchmarks.calvin.sim.tasks import NONE, first_task

__all__ = ["ACTION_SCALE", "CalvinTableEnv", "EnvConfig", "initial_scene_obs"]

ACTION_SCALE = (0.02, 0.05)  # m and rad per unit action
PHYSICS_HZ = 240
CONTROL_HZ = 30
STATIC_CAMERA = {
    "eye": (2.871459, -2.166602, 2.555160),
    "target": (-0.026242, -0.030233, 0.392752),
    "fov": 10.0,
}


def _mid(name: str) -> float:
    lo, hi = JOINT_RANGES[name]
    return 0.5 * (lo + hi)


def initial_scene_obs() -> np.ndarray:
    """The default start of the articulations (6,): door, drawer, button, switch at 0, both
    lights off."""
    return np.zeros(6)


@dataclass(frozen=True)
class EnvConfig:
    """Options of :class:`CalvinTableEnv`."""

    source: str = "primitives"
    """geometry: 'primitives' (the project's rebuild) or 'calvin' (CALVIN's files)"""
    data_dir: str | None = None
    """CALVIN's data directory (the 'calvin' source)"""
    horizon: int = 80
    """control steps before truncation"""
    render_size: int = 200
    """side of the static camera's square image (pixels)"""
    gripper_force: float = 40.0
    """force of each finger's position motor (N)"""
    slide_friction: float = 3.0
    """force of the door's and drawer's holding velocity motors (N)"""

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        if self.source == "calvin" and not self.data_dir:
            raise ValueError("data_dir: the 'calvin' source needs CALVIN's data directory")
        if not 1 <= self.horizon <= 100_000:
            raise ValueError(f"horizon: expected 1..100000, got {self.horizon}")
        if not 8 <= self.render_size <= 1024:
            raise ValueError(f"render_size: expected 8..1024, got {self.render_size}")
        if not 0 < self.gripper_force <= 1000:
            raise ValueError(f"gripper_force: expected (0, 1000], got {self.gripper_force}")
        if not 0 <= self.slide_friction <= 1000:
            raise ValueError(f"slide_friction: expected [0, 1000], got {self.slide_friction}")


class CalvinTableEnv(gym.Env):
    """CALVIN's table D (see the module doc). ``render_mode`` "rgb_array" renders the static
    camera with the TinyRenderer: (render_size, render_size, 3) uint8."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self, config: EnvConfig | None = None, render_mode: str | None = None, **kwargs: Any
    ):
        import pybullet as p

        self.config = config if config is not None else EnvConfig(**kwargs)
        if config is not None and kwargs:
            raise ValueError(f"pass either config or keyword options, not both ({sorted(kwargs)})")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._p = p
        self._cid = p.connect(p.DIRECT)
        p.resetSimulation(physicsClientId=self._cid)
        p.setGravity(0, 0, -9.81, physicsClientId=self._cid)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=self._cid)
        self.scene = load_scene(p, self._cid, self.config.source, self.config.data_dir)
        for f in self.scene.fingers:
            p.changeDynamics(self.scene.robot, f, lateralFriction=1.0, physicsClientId=self._cid)
        self._rest = np.asarray(INITIAL_JOINTS)
        self._ranges = self.scene.upper - self.scene.lower
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "robot_obs": spaces.Box(-np.inf, np.inf, (15,), np.float64),
                "scene_obs": spaces.Box(-np.inf, np.inf, (6,), np.float64),
            }
        )
        self._lights = np.zeros(2)  # lightbulb, led
        self._gripper_action = 1.0
        self._start = initial_scene_obs()
        self._t = 0
        self._horizon = self.config.horizon

    # ------------------------------------------------------------------ state

    def _joint(self, name: str) -> float:
        return float(
            self._p.getJointState(
                self.scene.table, self.scene.joints[name], physicsClientId=self._cid
            )[0]
        )

    def scene_obs(self) -> np.ndarray:
        """(6,) door, drawer, button, switch, lightbulb, LED."""
        return np.array([*(self._joint(n) for n in ARTICULATIONS), *self._lights])

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """TCP position (3,) and Euler angles (3,) in the world frame."""
        p = self._p
        s = p.getLinkState(
            self.scene.robot,
            self.scene.tcp,
            computeForwardKinematics=True,
            physicsClientId=self._cid,
        )
        return np.asarray(s[4]), np.asarray(p.getEulerFromQuaternion(s[5]))

    def robot_obs(self) -> np.ndarray:
        """(15,) TCP position, TCP Euler, gripper width, 7 arm joints, last gripper action."""
        p, sc = self._p, self.scene
        pos, eul = self.tcp_pose()
        width = sum(p.getJointState(sc.robot, f, physicsClientId=self._cid)[0] for f in sc.fingers)
        joints = [p.getJointState(sc.robot, j, physicsClientId=self._cid)[0] for j in sc.arm]
        return np.array([*pos, *eul, width, *joints, self._gripper_action])

    def _obs(self) -> dict[str, np.ndarray]:
        return {"robot_obs": self.robot_obs(), "scene_obs": self.scene_obs()}

    # ------------------------------------------------------------------ reset / step

    def _hold_articulations(self) -> None:
        p, sc, cid = self._p, self.scene, self._cid
        for name in ("base__slide", "base__drawer"):
            p.setJointMotorControl2(
                sc.table,
                sc.joints[name],
                p.VELOCITY_CONTROL,
                targetVelocity=0,
                force=self.config.slide_friction,
                physicsClientId=cid,
            )
        p.setJointMotorControl2(
            sc.table,
            sc.joints["base__button"],
            p.POSITION_CONTROL,
            targetPosition=0.0,
            force=4.0,
            physicsClientId=cid,
        )
        p.setJointMotorControl2(
            sc.table,
            sc.joints["base__switch"],
            p.VELOCITY_CONTROL,
            targetVelocity=0,
            force=4.0,
            physicsClientId=cid,
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        options = dict(options or {})
        p, sc, cid = self._p, self.scene, self._cid
        joints = np.asarray(options.get("robot_joints", INITIAL_JOINTS), np.float64)
        scene = np.asarray(options.get("scene_obs", initial_scene_obs()), np.float64)
        if joints.shape != (7,):
            raise ValueError(f"options['robot_joints']: expected shape (7,), got {joints.shape}")
        if scene.shape != (6,):
            raise ValueError(f"options['scene_obs']: expected shape (6,), got {scene.shape}")
        for name, q in zip(ARTICULATIONS, scene[:4], strict=True):
            lo, hi = JOINT_RANGES[name]
            p.resetJointState(
                sc.table, sc.joints[name], float(np.clip(q, lo, hi)), 0.0, physicsClientId=cid
            )
        for j, q in zip(sc.arm, joints, strict=True):
            p.resetJointState(sc.robot, j, float(q), 0.0, physicsClientId=cid)
        for f in sc.fingers:
            p.resetJointState(sc.robot, f, GRIPPER_OPEN, 0.0, physicsClientId=cid)
        self._lights = np.array(
            [float(self._joint("base__switch") > _mid("base__switch")), float(scene[5] > 0.5)]
        )
        self._button_down = self._joint("base__button") > _mid("base__button")
        self._gripper_action = 1.0
        self._hold_articulations()
        p.setJointMotorControlArray(
            sc.robot,
            list(sc.arm),
            p.POSITION_CONTROL,
            targetPositions=list(joints),
            forces=[MAX_JOINT_FORCE] * 7,
            physicsClientId=cid,
        )
        self._set_gripper(1.0)
        self._update_lights()
        self._start = self.scene_obs()
        self._t = 0
        self._horizon = int(options.get("horizon", self.config.horizon))
        return self._obs(), {"outcome": None}

    def _set_gripper(self, action: float) -> None:
        p, sc = self._p, self.scene
        target = GRIPPER_OPEN if action > 0 else 0.0
        for f in sc.fingers:
            p.setJointMotorControl2(
                sc.robot,
                f,
                p.POSITION_CONTROL,
                targetPosition=target,
                force=self.config.gripper_force,
                physicsClientId=self._cid,
            )

    def _update_lights(self) -> None:
        down = self._joint("base__button") > _mid("base__button")
        if down and not self._button_down:
            self._lights[1] = 1.0 - self._lights[1]
        self._button_down = down
        self._lights[0] = float(self._joint("base__switch") > _mid("base__switch"))
        self._show_lights()

    def _show_lights(self) -> None:
        if self.render_mode is None:
            return
        p, sc = self._p, self.scene
        bulb = (1.0, 0.9, 0.1, 1.0) if self._lights[0] else (0.9, 0.9, 0.9, 1.0)
        led = (0.1, 0.9, 0.1, 1.0) if self._lights[1] else (0.9, 0.9, 0.9, 1.0)
        p.changeVisualShape(
            sc.table, sc.links["light_link"], rgbaColor=bulb, physicsClientId=self._cid
        )
        p.changeVisualShape(
            sc.table, sc.links["led_link"], rgbaColor=led, physicsClientId=self._cid
        )

    def joint_targets(self, action: np.ndarray) -> np.ndarray:
        """Arm joint targets (7,) for a relative action (7,) from the current TCP pose."""
        p, sc = self._p, self.scene
        pos, eul = self.tcp_pose()
        a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        target_pos = pos + a[:3] * ACTION_SCALE[0]
        target_orn = p.getQuaternionFromEuler(eul + a[3:6] * ACTION_SCALE[1])
        q = p.calculateInverseKinematics(
            sc.robot,
            sc.tcp,
            target_pos.tolist(),
            target_orn,
            lowerLimits=[*sc.lower, 0.0, 0.0],
            upperLimits=[*sc.upper, GRIPPER_OPEN, GRIPPER_OPEN],
            jointRanges=[*self._ranges, GRIPPER_OPEN, GRIPPER_OPEN],
            restPoses=[*self._rest, GRIPPER_OPEN, GRIPPER_OPEN],
            maxNumIterations=100,
            residualThreshold=1e-4,
            physicsClientId=self._cid,
        )
        return np.asarray(q[:7])

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        p, sc, cid = self._p, self.scene, self._cid
        a = np.clip(np.asarray(action, np.float64).reshape(7), -1.0, 1.0)
        q = self.joint_targets(a)
        p.setJointMotorControlArray(
            sc.robot,
            list(sc.arm),
            p.POSITION_CONTROL,
            targetPositions=q.tolist(),
            forces=[MAX_JOINT_FORCE] * 7,
            physicsClientId=cid,
        )
        self._gripper_action = 1.0 if a[6] > 0 else -1.0
        self._set_gripper(a[6])
        for _ in range(PHYSICS_HZ // CONTROL_HZ):
            p.stepSimulation(physicsClientId=cid)
            self._update_lights()
        self._t += 1
        obs = self._obs()
        outcome = first_task(self._start, obs["scene_obs"])
        terminated = outcome is not None
        truncated = not terminated and self._t >= self._horizon
        info = {"outcome": outcome if terminated else (NONE if truncated else None), "t": self._t}
        return obs, float(terminated), terminated, truncated, info

    def landmarks(self) -> dict[str, np.ndarray]:
        """World positions (3,) of the handles, switch and button now
        (:func:`ldmg.benchmarks.calvin.sim.scene.landmarks`)."""
        return landmarks(self._p, self.scene)

    @property
    def start_scene_obs(self) -> np.ndarray:
        """The scene state (6,) at the episode's start (the oracle's reference)."""
        return self._start.copy()

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        p, n = self._p, self.config.render_size
        view = p.computeViewMatrix(
            STATIC_CAMERA["eye"], STATIC_CAMERA["target"], (0, 0, 1), physicsClientId=self._cid
        )
        proj = p.computeProjectionMatrixFOV(
            STATIC_CAMERA["fov"], 1.0, 0.01, 10.0, physicsClientId=self._cid
        )
        img = p.getCameraImage(
            n, n, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=self._cid
        )
        return np.asarray(img[2], np.uint8).reshape(n, n, 4)[..., :3].copy()

    def close(self) -> None:
        if getattr(self, "_cid", None) is not None:
            self._p.disconnect(physicsClientId=self._cid)
            self._cid = None
