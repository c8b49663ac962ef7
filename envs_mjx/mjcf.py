"""MJCF text of the MJX scenes: a Franka-Panda-like arm on a table, a CALVIN-like playtable and an
RLBench-like tabletop, built from Python string fragments, with the physics options and the
geometric constants the controller, tasks and experts share. `scene.load_scene` compiles them.


World frame: x points away from the robot across the table, y to the robot's left, z up. The table
top is the plane z = 0 and the robot base sits on it at the origin (the back edge of the table).

The arm follows the public (Craig / modified) DH parameters of the Franka Panda: each link's body
frame is `Trans(a_{i-1}, 0, 0) RotX(alpha_{i-1}) Trans(0, 0, d_i)` from its parent, with the hinge
along the body z axis; position actuators (kp 4500 / 2000), armature 0.1 and gravity compensation
(as the real arm's controller has), so it holds a pose exactly. Geometry is capsules, boxes,
spheres and planes only: MJX cannot collide cylinders with boxes and `mjx.ray` cannot see them.

Collision filtering (contype / conaffinity bits, `_BIT_*`) keeps only the pairs that matter: the
arm links collide with nothing; the two finger pads with the table, the objects and the fixture
handles; objects with the table and their supports (drawer bottom, chopping board, umbrella
stand); the playtable blocks with each other. Static furniture (cabinet, drawer housing and drawer
walls, bases) is visual only, so objects pass through it. That leaves 25 candidate pairs (82
contact slots) in the playtable and 33 (118) in the rlbench scene, and MJX keeps the deepest 32 /
40 of them (`max_contact_points`), more than can be active at once. Every geom is visible (groups
0-2, as `mujoco.Renderer` draws by default).

Physics: 1/240 s steps (8 per 30 Hz control step), implicitfast, Newton with 4 iterations and 6
line-search steps, pyramidal cones. CG drifted resting blocks, Euler sagged the arm and cost more,
elliptic cones cost 1.8x; see `PhysicsOptions`.
"""

import dataclasses
import math
from collections.abc import Sequence

import numpy as np

SCENE_NAMES = ("playtable", "rlbench")

# Franka Panda joint limits (rad), from the Panda datasheet.
PANDA_JOINT_LIMITS = np.array(
    [
        [-2.8973, 2.8973],
        [-1.7628, 1.7628],
        [-2.8973, 2.8973],
        [-3.0718, -0.0698],
        [-2.8973, 2.8973],
        [-0.0175, 3.7525],
        [-2.8973, 2.8973],
    ],
    np.float64,
)
# Modified DH parameters (a_{i-1}, d_i, alpha_{i-1}) of joints 1..7, then the flange.
PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
PANDA_FLANGE = 0.107  # flange offset along joint 7's axis
TCP_OFFSET = 0.1034  # flange -> point between the finger pads, along the hand's z axis
FINGER_TRAVEL = 0.04  # opening of each finger (m); fully open = 8 cm between the pads

# Home pose: hand 0.4 m above the table, pointing down, fingers closing along world y.
HOME_ARM_QPOS = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, math.pi / 4])

# Collision bits. A pair is checked when (contype1 & conaffinity2) | (contype2 & conaffinity1).
_BIT_TABLE = 1  # the table plane
_BIT_SUPPORT = 2  # static or fixture surfaces that objects rest against
_BIT_BLOCK = 4  # objects that collide with each other (playtable blocks)
_BIT_PAD = 8  # finger pads
_BIT_HANDLE = 16  # fixture parts the pads push or pull (handles, button, lever)
_BIT_BOARD = 32  # the chopping board (the knife rests on it)
_BIT_STAND = 64  # the umbrella stand's walls (the umbrella leans on them)

# Physics timestep: 30 Hz control with 8 substeps of 1/240 s.
TIMESTEP = 1.0 / 240.0

ROBOT_SEG = "robot"
BACKGROUND_SEG = "background"


def _f(*xs: float) -> str:
    return " ".join(f"{x:.9g}" for x in xs)


def _quat_rotx(alpha: float) -> tuple[float, float, float, float]:
    return (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)


def lookat_xyaxes(pos: Sequence[float], target: Sequence[float], up=(0.0, 0.0, 1.0)) -> str:
    """MJCF `xyaxes` of a camera at `pos` looking at `target` (MuJoCo cameras look along -z)."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, np.asarray(up, float))
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return _f(*x, *y)


# ----------------------------------------------------------------------------------------------
# The arm
# ----------------------------------------------------------------------------------------------

# Per link: (capsule segments in the link frame, radius, mass). Segment ends follow the DH frames.
_LINK_GEOMS = (
    (((0, 0, -0.19), (0, 0, -0.03)), 0.06, 2.9),  # link1: shoulder column
    (((0, 0, 0), (0, -0.19, 0)), 0.06, 2.7),  # link2: upper arm, first half
    (((0, 0, -0.13), (0, 0, -0.01), (0.0825, 0, 0)), 0.055, 2.0),  # link3: upper arm + elbow
    (((0, 0, 0), (-0.0825, 0.11, 0)), 0.055, 2.2),  # link4: elbow to forearm
    (((0, 0, -0.25), (0, 0, -0.02)), 0.05, 1.2),  # link5: forearm
    (((0, 0, -0.01), (0.088, 0, 0)), 0.045, 1.3),  # link6: wrist
    (((0, 0, -0.01), (0, 0, 0.07)), 0.042, 0.6),  # link7: flange column
)


def _arm_xml() -> str:
    """The arm body tree (base at the world origin) with its actuators and gripper coupling."""
    body = [
        '<body name="link0" childclass="robot">',
        f'<geom name="link0" type="capsule" fromto="{_f(0, 0, 0.02, 0, 0, 0.16)}" size="0.07"'
        ' mass="4"/>',
        '<geom name="base_plate" type="box" pos="0 0 0.01" size="0.11 0.11 0.01" mass="1"/>',
    ]
    closes = ["</body>"]
    for i, ((a, d, alpha), (segs, radius, mass)) in enumerate(
        zip(PANDA_DH, _LINK_GEOMS, strict=True), 1
    ):
        pos = (a, -d * math.sin(alpha), d * math.cos(alpha))
        lo, hi = PANDA_JOINT_LIMITS[i - 1]
        body.append(
            f'<body name="link{i}" pos="{_f(*pos)}" quat="{_f(*_quat_rotx(alpha))}" gravcomp="1">'
        )
        # Limits are enforced by the IK (targets are clipped) and the position actuators, so the
        # joints carry their range without limit constraints: 7 fewer constraint rows per step.
        body.append(f'<joint name="joint{i}" range="{_f(lo, hi)}" limited="false"/>')
        seg_mass = mass / (len(segs) - 1)
        for k in range(len(segs) - 1):
            body.append(
                f'<geom name="link{i}_{k}" type="capsule" fromto="{_f(*segs[k], *segs[k + 1])}"'
                f' size="{radius}" mass="{seg_mass:.4g}"/>'
            )
        closes.append("</body>")
    wrist_cam = lookat_xyaxes((0.07, 0.0, 0.02), (0.0, 0.0, 0.16), up=(1.0, 0.0, 0.0))
    hand_quat = _f(math.cos(-math.pi / 8), 0, 0, math.sin(-math.pi / 8))
    body += [
        # Hand: rotated -45 deg about the flange axis like the Panda hand, so joint 7 = pi/4 puts
        # the fingers' closing axis along the link-0 y axis.
        f'<body name="hand" pos="0 0 {PANDA_FLANGE}" quat="{hand_quat}" gravcomp="1">',
        '<geom name="hand" type="box" pos="0 0 0.03" size="0.022 0.095 0.028" mass="0.7"/>',
        f'<site name="ee" pos="0 0 {TCP_OFFSET}" size="0.005" group="4"/>',
        f'<camera name="wrist" pos="0.07 0 0.02" xyaxes="{wrist_cam}" fovy="75"/>',
    ]
    for side, sign in (("left", 1), ("right", -1)):
        body += [
            f'<body name="finger_{side}" pos="0 0 0.0584" gravcomp="1">',
            f'<joint name="finger_{side}" class="finger" axis="0 {sign} 0"/>',
            # Finger pads: inner face at y = +-q, so the pads touch when both joints are at 0.
            f'<geom name="pad_{side}" class="pad" pos="0 {sign * 0.007} 0.031"'
            ' size="0.01 0.007 0.022" mass="0.02"/>',
            "</body>",
        ]
    body.append("</body>")  # hand
    body += reversed(closes)
    actuators = []
    for i in range(1, 8):
        kp, kv, frc = (4500, 450, 87) if i <= 4 else (2000, 200, 12)
        actuators.append(
            f'<general name="joint{i}" joint="joint{i}" gainprm="{kp}" biasprm="0 -{kp} -{kv}"'
            f' biastype="affine" ctrlrange="{_f(*PANDA_JOINT_LIMITS[i - 1])}"'
            f' forcerange="-{frc} {frc}"/>'
        )
    # One actuator on the mean finger opening (tendon "split"), ctrl in metres per finger; the
    # equality constraint keeps the two fingers symmetric.
    actuators.append(
        f'<general name="gripper" tendon="split" gainprm="2000" biasprm="0 -2000 -100"'
        f' biastype="affine" ctrlrange="0 {FINGER_TRAVEL}" forcerange="-20 20"/>'
    )
    return "\n".join(
        [
            "<worldbody>",
            *body,
            "</worldbody>",
            "<tendon><fixed name='split'>",
            "<joint joint='finger_left' coef='0.5'/><joint joint='finger_right' coef='0.5'/>",
            "</fixed></tendon>",
            "<equality><joint joint1='finger_left' joint2='finger_right'"
            " solimp='0.95 0.99 0.001' solref='0.01 1'/></equality>",
            "<actuator>",
            *actuators,
            "</actuator>",
        ]
    )


ARM_BODIES = ("link0", *(f"link{i}" for i in range(1, 8)), "hand", "finger_left", "finger_right")


# ----------------------------------------------------------------------------------------------
# Shared pieces
# ----------------------------------------------------------------------------------------------


def _defaults() -> str:
    o = _BIT_TABLE | _BIT_SUPPORT | _BIT_BLOCK | _BIT_PAD
    return f"""
<default>
  <geom contype="0" conaffinity="0" rgba="0.8 0.8 0.8 1"/>
  <default class="robot">
    <joint damping="1" armature="0.1"/>
    <geom rgba="0.92 0.92 0.95 1"/>
    <default class="finger">
      <joint type="slide" range="0 {FINGER_TRAVEL}" damping="5" armature="0.05"/>
    </default>
    <default class="pad">
      <geom type="box" contype="{_BIT_PAD}" conaffinity="{_BIT_TABLE | _BIT_HANDLE}"
            friction="1.5 0.01 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"
            rgba="0.25 0.25 0.28 1"/>
    </default>
  </default>
  <default class="visual"><geom contype="0" conaffinity="0"/></default>
  <default class="support"><geom contype="{_BIT_SUPPORT}" conaffinity="0"/></default>
  <default class="handle"><geom contype="{_BIT_HANDLE}" conaffinity="0"/></default>
  <default class="block"><geom type="box" contype="{_BIT_BLOCK}" conaffinity="{o}"/></default>
</default>"""


FRONT_CAMERA_POS = (1.25, 0.0, 1.05)


def _table_and_cameras() -> str:
    # High above the far edge of the table, so the cabinet walls hide nothing of the workspace.
    front = lookat_xyaxes(FRONT_CAMERA_POS, (0.4, 0.0, 0.0))
    return f"""
<light name="sun" directional="true" pos="0.4 0 2" dir="0 0.2 -1" diffuse="0.7 0.7 0.7"/>
<geom name="floor" type="plane" pos="0.35 0 -0.75" size="2 2 0.1" rgba="0.55 0.55 0.6 1"/>
<geom name="table" type="plane" pos="0.35 0 0" size="0.55 0.65 0.05"
      contype="{_BIT_TABLE}" conaffinity="0" friction="1 0.005 0.0001" rgba="0.72 0.6 0.45 1"/>
<geom name="table_slab" type="box" pos="0.35 0 -0.026" size="0.55 0.65 0.025"
      rgba="0.62 0.5 0.37 1"/>
<camera name="front" pos="{_f(*FRONT_CAMERA_POS)}" xyaxes="{front}" fovy="55"/>"""


# ----------------------------------------------------------------------------------------------
# Playtable (CALVIN-like)
# ----------------------------------------------------------------------------------------------

DRAWER_TRAVEL = 0.2  # the drawer slides out toward the robot (-x) by up to 20 cm
SLIDER_TRAVEL = 0.14  # the door's centre moves in [-0.14, 0.14] m along y
BUTTON_TRAVEL = 0.015  # the button presses down by up to 1.5 cm
SWITCH_RANGE = 0.5  # the lever turns in [-0.5, 0.5] rad about y; > 0 (tip pushed +x) is "on"


def _playtable_xml() -> str:
    wood, light_wood, grey, dark = (
        "0.55 0.42 0.3 1",
        "0.78 0.66 0.5 1",
        "0.3 0.3 0.3 1",
        "0.2 0.2 0.2 1",
    )
    handle = 'class="handle" type="capsule"'
    block = 'class="block"'
    # Layout: cabinet (open-topped compartment x 0.575-0.74, y -0.28-0.28, behind a sliding
    # door), drawer in a housing on the robot's right, button and LED on its left, switch and
    # light bulb at the cabinet's right. Static furniture is visual only (segmentation 0).
    return f"""<worldbody>
<body name="cabinet" childclass="visual">
  <geom name="cabinet_back" type="box" pos="0.75 0 0.07" size="0.01 0.3 0.07" rgba="{wood}"/>
  <geom name="cabinet_left" type="box" pos="0.66 0.29 0.07" size="0.095 0.01 0.07" rgba="{wood}"/>
  <geom name="cabinet_right" type="box" pos="0.66 -0.29 0.07" size="0.095 0.01 0.07"
        rgba="{wood}"/>
  <geom name="cabinet_rail" type="box" pos="0.567 0 0.004" size="0.012 0.3 0.004" rgba="{wood}"/>
</body>
<body name="slider" pos="0.555 0 0">
  <joint name="slider" type="slide" axis="0 1 0" range="{-SLIDER_TRAVEL} {SLIDER_TRAVEL}"
         damping="20" armature="0.5"/>
  <geom name="slider_door" type="box" pos="0.012 0 0.065" size="0.008 0.14 0.057"
        rgba="{light_wood}" mass="0.5"/>
  <geom name="slider_handle" {handle} fromto="-0.012 0 0.05 -0.012 0 0.1" size="0.009"
        rgba="{dark}" mass="0.05"/>
</body>
<body name="drawer_housing" childclass="visual">
  <geom name="housing_top" type="box" pos="0.43 -0.44 0.095" size="0.12 0.13 0.005"
        rgba="{wood}"/>
  <geom name="housing_left" type="box" pos="0.43 -0.315 0.045" size="0.12 0.005 0.045"
        rgba="{wood}"/>
  <geom name="housing_right" type="box" pos="0.43 -0.565 0.045" size="0.12 0.005 0.045"
        rgba="{wood}"/>
  <geom name="housing_back" type="box" pos="0.545 -0.44 0.045" size="0.005 0.12 0.045"
        rgba="{wood}"/>
</body>
<body name="drawer" pos="0.31 -0.44 0">
  <joint name="drawer" type="slide" axis="-1 0 0" range="0 {DRAWER_TRAVEL}" damping="20"
         armature="0.5"/>
  <geom name="drawer_bottom" class="support" type="box" pos="0.11 0 0.008"
        size="0.11 0.118 0.006" rgba="{light_wood}" mass="0.4"/>
  <geom name="drawer_front" type="box" pos="0.005 0 0.045" size="0.005 0.118 0.04"
        rgba="{light_wood}" mass="0.1"/>
  <geom name="drawer_back" type="box" pos="0.215 0 0.035" size="0.005 0.118 0.03"
        rgba="{light_wood}" mass="0.1"/>
  <geom name="drawer_left" type="box" pos="0.11 0.113 0.035" size="0.11 0.005 0.03"
        rgba="{light_wood}" mass="0.05"/>
  <geom name="drawer_right" type="box" pos="0.11 -0.113 0.035" size="0.11 0.005 0.03"
        rgba="{light_wood}" mass="0.05"/>
  <geom name="drawer_handle" {handle} fromto="-0.025 -0.045 0.055 -0.025 0.045 0.055"
        size="0.008" rgba="{dark}" mass="0.05"/>
  <geom name="drawer_handle_l" type="box" pos="-0.012 0.045 0.055" size="0.012 0.005 0.005"
        rgba="{grey}"/>
  <geom name="drawer_handle_r" type="box" pos="-0.012 -0.045 0.055" size="0.012 0.005 0.005"
        rgba="{grey}"/>
</body>
<body name="button_base" childclass="visual">
  <geom name="button_base" type="box" pos="0.42 0.44 0.015" size="0.045 0.045 0.015"
        rgba="{grey}"/>
</body>
<body name="button" pos="0.42 0.44 0.03" gravcomp="1">
  <joint name="button" type="slide" axis="0 0 1" range="{-BUTTON_TRAVEL} 0" stiffness="60"
         damping="2" armature="0.05"/>
  <geom name="button" class="handle" type="sphere" size="0.02" mass="0.02" rgba="0.9 0.9 0.9 1"/>
</body>
<body name="led" pos="0.39 0.47 0.032">
  <geom name="led" type="box" size="0.008 0.008 0.003" rgba="0.15 0.15 0.15 1"/>
</body>
<body name="switch_base" childclass="visual">
  <geom name="switch_base" type="box" pos="0.6 -0.4 0.02" size="0.025 0.025 0.02"
        rgba="{grey}"/>
</body>
<body name="switch" pos="0.6 -0.4 0.04" gravcomp="1">
  <joint name="switch" type="hinge" axis="0 1 0" range="{-SWITCH_RANGE} {SWITCH_RANGE}"
         damping="0.1" armature="0.002"/>
  <geom name="switch" {handle} fromto="0 0 0 0 0 0.07" size="0.009" mass="0.02"
        rgba="0.85 0.85 0.2 1"/>
</body>
<body name="lightbulb" pos="0.75 -0.2 0.14">
  <geom name="lightbulb_post" type="capsule" fromto="0 0 0 0 0 0.04" size="0.006"
        rgba="{grey}"/>
  <geom name="lightbulb" type="sphere" pos="0 0 0.065" size="0.025" rgba="0.2 0.2 0.15 1"/>
</body>
<body name="red_block" pos="0.42 0.05 0.025"><freejoint name="red_block"/>
  <geom name="red_block" {block} size="0.025 0.025 0.025" mass="0.1" rgba="0.85 0.12 0.1 1"/>
</body>
<body name="blue_block" pos="0.36 -0.17 0.02"><freejoint name="blue_block"/>
  <geom name="blue_block" {block} size="0.05 0.02 0.02" mass="0.12" rgba="0.12 0.3 0.85 1"/>
</body>
<body name="pink_block" pos="0.34 0.22 0.015"><freejoint name="pink_block"/>
  <geom name="pink_block" {block} size="0.03 0.03 0.015" mass="0.08" rgba="0.95 0.45 0.72 1"/>
</body>
</worldbody>"""


# Segmentation: object name -> bodies whose geoms carry its id (after background and robot).
PLAYTABLE_SEG = {
    "red_block": ("red_block",),
    "blue_block": ("blue_block",),
    "pink_block": ("pink_block",),
    "drawer": ("drawer",),
    "slider": ("slider",),
    "button": ("button",),
    "switch": ("switch",),
    "led": ("led",),
    "lightbulb": ("lightbulb",),
}
PLAYTABLE_OBJECTS = ("red_block", "blue_block", "pink_block")
PLAYTABLE_FIXTURES = ("drawer", "slider", "button", "switch")


# ----------------------------------------------------------------------------------------------
# RLBench-like tabletop
# ----------------------------------------------------------------------------------------------

CUP_HALF = 0.035  # outer half width of a cup (m)
CUP_HEIGHT = 0.08
CUP_WALL = 0.005
UMBRELLA_STAND_POS = (0.5, 0.32)
UMBRELLA_STAND_HEIGHT = 0.15


def _walls(prefix: str, inner: float, t: float, h: float, attrs: str) -> str:
    """Four box walls of a square tube: inner half width `inner`, thickness `t`, half height h."""
    spans = (
        (inner + t, 0, t, inner + 2 * t),
        (-inner - t, 0, t, inner + 2 * t),
        (0, inner + t, inner, t),
        (0, -inner - t, inner, t),
    )
    return "".join(
        f'<geom name="{prefix}{k}" type="box" pos="{_f(x, y, h)}" size="{_f(sx, sy, h)}" {attrs}/>'
        for k, (x, y, sx, sy) in enumerate(spans)
    )


def _cup(name: str, pos: Sequence[float], rgba: str) -> str:
    w, t, h = CUP_HALF, CUP_WALL, CUP_HEIGHT / 2
    # The floor rests on the table; the walls collide with the finger pads only (grasp a wall).
    walls = _walls(
        f"{name}_wall", w - 2 * t, t, h, f'conaffinity="{_BIT_PAD}" mass="0.02" rgba="{rgba}"'
    )
    return f"""<body name="{name}" pos="{_f(*pos)}"><freejoint name="{name}"/>
  <geom name="{name}_floor" type="box" pos="0 0 {t}" size="{_f(w, w, t)}" rgba="{rgba}"
        conaffinity="{_BIT_TABLE}" mass="0.04"/>
  {walls}
</body>"""


def _rlbench_xml() -> str:
    ux, uy = UMBRELLA_STAND_POS
    stand = _walls(
        "umbrella_stand",
        0.045,
        0.006,
        UMBRELLA_STAND_HEIGHT / 2,
        f'contype="{_BIT_STAND}" rgba="0.4 0.4 0.45 1"',
    )
    # The chopping board and the umbrella stand are mocap bodies: immovable, posed per world
    # through data.mocap_pos. The umbrella is short enough (35 cm) that a top-down grasp can
    # lift it clear of its 15 cm stand.
    return f"""<worldbody>
{_cup("target_cup", (0.42, 0.05, 0.0), "0.85 0.15 0.15 1")}
{_cup("distractor_cup", (0.32, 0.2, 0.0), "0.15 0.35 0.85 1")}
<body name="knife" pos="0.45 -0.2 0" euler="0 0 0.3"><freejoint name="knife"/>
  <geom name="knife_handle" type="box" pos="0 0 0.01" size="0.05 0.012 0.01" mass="0.06"
        conaffinity="{_BIT_TABLE | _BIT_BOARD | _BIT_PAD}" rgba="0.12 0.12 0.12 1"/>
  <geom name="knife_blade" type="box" pos="0.12 0 0.0025" size="0.07 0.016 0.0025" mass="0.04"
        conaffinity="{_BIT_TABLE | _BIT_BOARD}" rgba="0.78 0.8 0.84 1"/>
</body>
<body name="chopping_board" mocap="true" pos="0.4 -0.42 0">
  <geom name="chopping_board" type="box" pos="0 0 0.01" size="0.12 0.08 0.01"
        contype="{_BIT_BOARD}" rgba="0.8 0.62 0.38 1"/>
</body>
<body name="umbrella" pos="{_f(ux, uy, 0)}"><freejoint name="umbrella"/>
  <geom name="umbrella_shaft" type="capsule" fromto="0 0 0.008 0 0 0.28" size="0.008"
        conaffinity="{_BIT_TABLE}" mass="0.06" rgba="0.2 0.2 0.25 1"/>
  <geom name="umbrella_canopy" type="capsule" fromto="0 0 0.07 0 0 0.22" size="0.026"
        conaffinity="{_BIT_STAND}" mass="0.12" rgba="0.1 0.45 0.3 1"/>
  <geom name="umbrella_handle" type="capsule" fromto="0 0 0.285 0 0 0.35" size="0.013"
        conaffinity="{_BIT_PAD}" mass="0.04" rgba="0.35 0.2 0.1 1"/>
</body>
<body name="umbrella_stand" mocap="true" pos="{_f(ux, uy, 0)}">{stand}</body>
</worldbody>"""


RLBENCH_SEG = {
    "target_cup": ("target_cup",),
    "distractor_cup": ("distractor_cup",),
    "knife": ("knife",),
    "chopping_board": ("chopping_board",),
    "umbrella": ("umbrella",),
    "umbrella_stand": ("umbrella_stand",),
}
RLBENCH_OBJECTS = ("target_cup", "distractor_cup", "knife", "umbrella")
RLBENCH_FIXTURES = ()


# ----------------------------------------------------------------------------------------------
# Assembly
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """MuJoCo `<option>` settings (and MJX contact caps) of a scene; see `DEFAULT_OPTIONS`."""

    timestep: float = TIMESTEP  # seconds per physics step
    iterations: int = 4  # constraint solver iterations
    ls_iterations: int = 6  # line-search iterations per solver iteration
    solver: str = "Newton"  # "Newton" or "CG" (MJX has no PGS)
    cone: str = "pyramidal"  # friction cone: "pyramidal" or "elliptic"
    integrator: str = "implicitfast"  # implicit in velocity: actuator damping (kv) stays stable
    max_contact_points: int = -1  # MJX: keep only the deepest N contacts (-1: all)
    max_geom_pairs: int = -1  # MJX: collide only the N closest pairs per geom-type group

    def __post_init__(self):
        if not self.timestep > 0:
            raise ValueError(f"PhysicsOptions.timestep must be > 0, got {self.timestep}")
        if self.solver not in ("Newton", "CG"):
            raise ValueError(f"PhysicsOptions.solver must be 'Newton' or 'CG', got {self.solver!r}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"PhysicsOptions.cone must be pyramidal/elliptic, got {self.cone!r}")
        if self.integrator not in ("Euler", "implicitfast", "RK4"):
            raise ValueError(f"PhysicsOptions.integrator unsupported by MJX: {self.integrator!r}")
        if self.iterations < 1 or self.ls_iterations < 1:
            raise ValueError("PhysicsOptions.iterations and ls_iterations must be >= 1")


def scene_xml(name: str, options: PhysicsOptions | None = None) -> str:
    """The full MJCF text of scene `name` (one of SCENE_NAMES)."""
    builders = {"playtable": _playtable_xml, "rlbench": _rlbench_xml}
    if name not in builders:
        raise ValueError(f"unknown scene {name!r}; expected one of {SCENE_NAMES}")
    o = DEFAULT_OPTIONS[name] if options is None else options
    numerics = "".join(
        f'<numeric name="{k}" data="{v}"/>'
        for k, v in (
            ("max_contact_points", o.max_contact_points),
            ("max_geom_pairs", o.max_geom_pairs),
        )
        if v > 0
    )
    return "\n".join(
        [
            f'<mujoco model="{name}">',
            '<compiler angle="radian" autolimits="true"/>',
            f'<option timestep="{o.timestep:.9g}" iterations="{o.iterations}"'
            f' ls_iterations="{o.ls_iterations}" solver="{o.solver}" cone="{o.cone}"'
            f' integrator="{o.integrator}">',
            # No <flag> is disabled: there are no sensors, fluid forces or frictionloss to skip,
            # and warmstart (on) saves Newton iterations. eulerdamp only matters for Euler.
            "</option>",
            f"<custom>{numerics}</custom>" if numerics else "",
            '<visual><global offwidth="640" offheight="480"/></visual>',
            '<asset><material name="default" rgba="0.8 0.8 0.8 1"/></asset>',
            _defaults(),
            "<worldbody>",
            _table_and_cameras(),
            "</worldbody>",
            _arm_xml(),
            builders[name](),
            "</mujoco>",
        ]
    )


# Per-scene defaults. The contact caps exceed the most contacts that can be active at once (all
# objects resting, one grasped, a stack or a knife on the board) and cut the solver's rows from
# 335 to 135 (playtable) and from 475 to 167 (rlbench).
DEFAULT_OPTIONS = {
    "playtable": PhysicsOptions(max_contact_points=32),
    "rlbench": PhysicsOptions(max_contact_points=40),
}
