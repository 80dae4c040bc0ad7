"""CALVIN's table D and the Franka Panda in a pybullet client: the two geometry sources.

``primitives`` (the default) rebuilds the table from boxes: every joint at the origin, axis
and range of CALVIN's ``calvin_table_D.urdf`` (already multiplied by CALVIN's global scaling
0.8, which pybullet also applies to joint ranges), the links as boxes sized from the bounding
boxes of CALVIN's meshes, and pybullet_data's ``franka_panda/panda.urdf``. It needs nothing
outside this project. ``calvin`` loads CALVIN's own files from a directory (a CALVIN install's
``data/`` folder, or ``/work/shared/calvin/scene_D``): ``calvin_table_D/urdf/calvin_table_D.urdf``
at scaling 0.8 and ``franka_panda/panda_longer_finger.urdf``.

Both sources name their joints and links as CALVIN does, so the env reads them by name.
:func:`landmarks` gives the world positions of the handles, the switch and the button
(points fixed in the links' frames, the same for both sources) for measuring how far the
rebuild is from CALVIN's files.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ARTICULATIONS",
    "INITIAL_JOINTS",
    "JOINT_RANGES",
    "ROBOT_BASE",
    "SOURCES",
    "Scene",
    "landmarks",
    "load_scene",
    "primitives_urdf",
]

SCALE = 0.8  # CALVIN's global scaling of the table
SOURCES = ("primitives", "calvin")
ROBOT_BASE = (-0.34, -0.46, 0.24)
INITIAL_JOINTS = (
    -1.21779206,
    1.03987646,
    2.11978261,
    -2.34205014,
    -0.87015947,
    1.64119353,
    0.55344866,
)
GRIPPER_OPEN = 0.04  # per finger, m
MAX_JOINT_FORCE = 200.0
# The articulated joints, in CALVIN's scene_obs order.
ARTICULATIONS = ("base__slide", "base__drawer", "base__button", "base__switch")
# Joint ranges in the simulator (CALVIN's URDF ranges x 0.8, as pybullet scales them).
JOINT_RANGES = {
    "base__slide": (0.0, 0.35 * SCALE),
    "base__drawer": (0.0, 0.275 * SCALE),
    "base__button": (0.0, 0.025 * SCALE),
    "base__switch": (0.0, 0.11 * SCALE),
}
TABLE_FILE = "calvin_table_D/urdf/calvin_table_D.urdf"
PANDA_FILE = "franka_panda/panda_longer_finger.urdf"
TCP_LINK = "panda_grasptarget"

# Points in the (unscaled) link frames of CALVIN's meshes, read from their vertex clusters:
# the door's handle bar, the drawer's handle bar, the switch's lever, the button's top.
LANDMARKS = {
    "door_handle": ("slide_link", (0.175, 0.0, 0.0825)),
    "drawer_handle": ("drawer_link", (0.0, 0.05, 0.3075)),
    "switch": ("switch_link", (0.0, 0.06, -0.01)),
    "button": ("button_link", (0.0, 0.03, 0.0)),
}


@dataclass
class Scene:
    """Body ids and joint/link indices of a loaded scene (one pybullet client)."""

    client: int
    source: str
    table: int
    robot: int
    joints: dict[str, int]  # articulated joint name -> index in ``table``
    links: dict[str, int]  # table link name -> index
    arm: tuple[int, ...]  # the 7 arm joints of ``robot``
    fingers: tuple[int, int]
    tcp: int  # the TCP link of ``robot``
    lower: np.ndarray  # (7,) arm joint limits
    upper: np.ndarray


# ----------------------------------------------------------------------------- the rebuild


def _box(name: str, lo: tuple[float, ...], hi: tuple[float, ...], rgba: str) -> str:
    """A visual + collision box spanning ``lo``..``hi`` (unscaled link frame, scaled here)."""
    c = " ".join(f"{SCALE * (a + b) / 2:.5f}" for a, b in zip(lo, hi, strict=True))
    s = " ".join(f"{SCALE * (b - a):.5f}" for a, b in zip(lo, hi, strict=True))
    geo = f'<origin xyz="{c}" rpy="0 0 0"/><geometry><box size="{s}"/></geometry>'
    return (
        f'<visual name="{name}">{geo}<material name="{name}"><color rgba="{rgba}"/></material>'
        f"</visual><collision>{geo}</collision>"
    )


def _link(name: str, boxes: list[str], mass: float) -> str:
    inertia = 'ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"'
    return (
        f'<link name="{name}"><inertial><mass value="{mass}"/><inertia {inertia}/></inertial>'
        + "".join(boxes)
        + "</link>"
    )


def _joint(name: str, kind: str, child: str, xyz: tuple, rpy: tuple, axis=(0, 0, 0), hi=0.0):
    o = " ".join(f"{SCALE * v:.6f}" for v in xyz)
    r = " ".join(f"{v:.10f}" for v in rpy)
    a = " ".join(str(v) for v in axis)
    lim = f'<limit lower="0" upper="{SCALE * hi:.6f}" effort="0" velocity="0"/>'
    return (
        f'<joint name="{name}" type="{kind}"><origin xyz="{o}" rpy="{r}"/>'
        f'<parent link="base_link"/><child link="{child}"/><axis xyz="{a}"/>{lim}</joint>'
    )


WOOD = "0.55 0.4 0.28 1"
WHITE = "0.9 0.9 0.9 1"
GRAY = "0.4 0.4 0.4 1"


def primitives_urdf() -> str:
    """The URDF text of the rebuilt table (boxes; dimensions already scaled by 0.8)."""
    s = 1 / SCALE  # base boxes are given in world metres below; _box scales by 0.8
    w = lambda *v: tuple(x * s for x in v)  # noqa: E731
    base = [
        _box("top", w(-0.44, -0.18, 0.42), w(0.44, 0.02, 0.46), WOOD),  # the desk top
        _box("apron_l", w(-0.40, -0.16, 0.30), w(-0.02, 0.16, 0.42), WOOD),  # left of drawer
        _box("apron_r", w(0.38, -0.16, 0.30), w(0.40, 0.16, 0.42), WOOD),
        _box("drawer_back", w(-0.02, 0.06, 0.30), w(0.38, 0.16, 0.42), WOOD),
        *(
            _box(f"leg{i}", w(x - 0.02, y - 0.016, 0.0), w(x + 0.02, y + 0.016, 0.42), WOOD)
            for i, (x, y) in enumerate(
                [(-0.42, -0.164), (0.42, -0.164), (-0.42, 0.164), (0.42, 0.164)]
            )
        ),
        _box("back", w(-0.44, 0.16, 0.42), w(0.44, 0.18, 0.648), WOOD),  # the back wall
        _box("roof", w(-0.44, 0.128, 0.628), w(0.44, 0.18, 0.648), WOOD),
        _box("side_l", w(-0.44, 0.02, 0.42), w(-0.40, 0.18, 0.648), WOOD),
        _box("side_r", w(0.40, 0.02, 0.42), w(0.44, 0.18, 0.648), WOOD),
    ]
    parts = [_link("base_link", base, 0.0)]
    parts.append(
        _link(
            "button_link",
            [_box("button", (-0.04, 0.0, -0.04), (0.04, 0.03, 0.04), "0 0 0 1")],
            0.15,
        )
    )
    parts.append(
        _joint(
            "base__button",
            "prismatic",
            "button_link",
            (-0.15, -0.15, 0.575),
            (math.pi / 2, 0, 0),
            (0, -1, 0),
            0.025,
        )
    )
    parts.append(
        _link(
            "switch_link", [_box("switch", (-0.075, 0.0, -0.03), (0.075, 0.08, 0.01), GRAY)], 0.24
        )
    )
    parts.append(
        _joint(
            "base__switch",
            "prismatic",
            "switch_link",
            (0.375, 0.0761602540378436, 0.618612159321677),
            (5 * math.pi / 6, 0, 0),
            (0, 0, -1),
            0.11,
        )
    )
    door = [
        _box("panel", (0.0, -0.138, 0.0), (0.35, 0.138, 0.025), WHITE),
        _box("bar", (0.15, -0.1, 0.065), (0.2, 0.1, 0.1), GRAY),
        _box("stem_lo", (0.165, -0.1, 0.025), (0.185, -0.08, 0.065), GRAY),
        _box("stem_hi", (0.165, 0.08, 0.025), (0.185, 0.1, 0.065), GRAY),
    ]
    parts.append(_link("slide_link", door, 1.5))
    parts.append(
        _joint(
            "base__slide",
            "prismatic",
            "slide_link",
            (-0.125, 0.09375, 0.66908),
            (math.pi / 3, 0, 0),
            (-1, 0, 0),
            0.35,
        )
    )
    drawer = [
        _box("bottom", (-0.275, -0.025, -0.075), (0.275, 0.0, 0.225), WHITE),
        _box("front", (-0.275, 0.0, 0.2), (0.275, 0.1, 0.225), WHITE),
        _box("back", (-0.25, 0.0, -0.075), (0.25, 0.1, -0.05), WHITE),
        _box("side_l", (-0.275, 0.0, -0.075), (-0.25, 0.1, 0.2), WHITE),
        _box("side_r", (0.25, 0.0, -0.075), (0.275, 0.1, 0.2), WHITE),
        _box("bar", (-0.14, 0.025, 0.29), (0.14, 0.075, 0.325), GRAY),
        _box("stem_l", (-0.14, 0.035, 0.225), (-0.12, 0.065, 0.29), GRAY),
        _box("stem_r", (0.12, 0.035, 0.225), (0.14, 0.065, 0.29), GRAY),
    ]
    parts.append(_link("drawer_link", drawer, 4.2))
    parts.append(
        _joint(
            "base__drawer",
            "prismatic",
            "drawer_link",
            (0.225, 0.0, 0.4),
            (math.pi / 2, 0, 0),
            (0, 0, 1),
            0.275,
        )
    )
    parts.append(
        _link("led_link", [_box("led", (-0.1, 0.0, -0.025), (0.1, 0.02, 0.025), WHITE)], 0.2)
    )
    parts.append(
        _joint(
            "base__led", "fixed", "led_link", (-0.15, 0.2, 0.809807621135331), (math.pi / 2, 0, 0)
        )
    )
    parts.append(
        _link("light_link", [_box("light", (-0.035, 0.0, -0.07), (0.035, 0.062, 0.0), WHITE)], 0.17)
    )
    parts.append(
        _joint("base__light", "fixed", "light_link", (0.375, 0.165, 0.80981), (math.pi / 2, 0, 0))
    )
    # the right cabinet behind the switch: its front face is the door's back plane (the
    # door's joint frame, z <= 0), leaning back 30 degrees
    cabinet = [_box("cabinet", (0.3625, -0.138, -0.12), (0.65, 0.138, 0.0), WOOD)]
    parts.append(_link("cabinet_link", cabinet, 1.0))
    parts.append(
        _joint(
            "base__cabinet",
            "fixed",
            "cabinet_link",
            (-0.125, 0.09375, 0.66908),
            (math.pi / 3, 0, 0),
        )
    )
    parts.append(
        _link(
            "plank_link", [_box("plank", (-0.325, 0.0, -0.088), (0.325, 0.025, 0.088), WOOD)], 2.8
        )
    )
    parts.append(
        _joint("base__plank", "fixed", "plank_link", (-0.125, 0.1125, 0.525), (math.pi / 2, 0, 0))
    )
    return (
        '<?xml version="1.0"?><robot name="calvin_table_D_primitives">'
        + "".join(parts)
        + "</robot>"
    )


_URDF_CACHE: dict[str, str] = {}


def _primitives_file() -> str:
    """The rebuilt table's URDF written once per process to a temporary file."""
    text = primitives_urdf()
    path = _URDF_CACHE.get(text)
    if path is None or not os.path.exists(path):
        fd, path = tempfile.mkstemp(prefix="ldmg_calvin_table_", suffix=".urdf")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        _URDF_CACHE[text] = path
    return path


# ----------------------------------------------------------------------------- loading


def _names(p: Any, body: int, cid: int) -> tuple[dict[str, int], dict[str, int]]:
    joints, links = {}, {}
    for j in range(p.getNumJoints(body, physicsClientId=cid)):
        info = p.getJointInfo(body, j, physicsClientId=cid)
        joints[info[1].decode()] = j
        links[info[12].decode()] = j
    return joints, links


def load_scene(
    p: Any, cid: int, source: str = "primitives", data_dir: str | os.PathLike | None = None
) -> Scene:
    """Load the table and the Panda into client ``cid`` (of the pybullet module ``p``).

    ``source`` "primitives" needs nothing outside the project; "calvin" reads CALVIN's files
    under ``data_dir`` (see the module doc)."""
    import pybullet_data

    if source not in SOURCES:
        raise ValueError(f"source: expected one of {SOURCES}, got {source!r}")
    if source == "primitives":
        table = p.loadURDF(_primitives_file(), [0, 0, 0], useFixedBase=True, physicsClientId=cid)
        robot_file = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
    else:
        if data_dir is None:
            raise ValueError("data_dir: the 'calvin' source needs CALVIN's data directory")
        root = Path(data_dir)
        for rel in (TABLE_FILE, PANDA_FILE):
            if not (root / rel).exists():
                raise FileNotFoundError(f"data_dir: {root / rel} does not exist")
        table = p.loadURDF(
            str(root / TABLE_FILE),
            [0, 0, 0],
            useFixedBase=True,
            globalScaling=SCALE,
            physicsClientId=cid,
        )
        robot_file = str(root / PANDA_FILE)
    robot = p.loadURDF(
        robot_file, list(ROBOT_BASE), [0, 0, 0, 1], useFixedBase=True, physicsClientId=cid
    )
    t_joints, t_links = _names(p, table, cid)
    r_joints, r_links = _names(p, robot, cid)
    arm = tuple(r_joints[f"panda_joint{i}"] for i in range(1, 8))
    fingers = (r_joints["panda_finger_joint1"], r_joints["panda_finger_joint2"])
    lower = np.array([p.getJointInfo(robot, j, physicsClientId=cid)[8] for j in arm])
    upper = np.array([p.getJointInfo(robot, j, physicsClientId=cid)[9] for j in arm])
    return Scene(
        client=cid,
        source=source,
        table=table,
        robot=robot,
        joints={n: t_joints[n] for n in ARTICULATIONS},
        links=t_links,
        arm=arm,
        fingers=fingers,
        tcp=r_links[TCP_LINK],
        lower=lower,
        upper=upper,
    )


def landmarks(p: Any, scene: Scene) -> dict[str, np.ndarray]:
    """World positions (3,) of the door handle, drawer handle, switch lever and button top at
    the scene's current joint states (points of :data:`LANDMARKS`, scaled by 0.8)."""
    out = {}
    for name, (link, local) in LANDMARKS.items():
        state = p.getLinkState(
            scene.table,
            scene.links[link],
            computeForwardKinematics=True,
            physicsClientId=scene.client,
        )
        pos, orn = state[4], state[5]
        local_scaled = [SCALE * v for v in local]
        world, _ = p.multiplyTransforms(pos, orn, local_scaled, [0, 0, 0, 1])
        out[name] = np.asarray(world)
    return out
