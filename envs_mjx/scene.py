"""Compiled scenes: `load_scene` builds a scene's MJCF (`mjcf.py`) for MuJoCo and MJX and resolves
the ids the controller, tasks and camera need (`Scene`); contact-pair introspection and the home
keyframe's data.
"""

import dataclasses
import functools
from collections.abc import Sequence

import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.mjcf import (
    ARM_BODIES,
    BACKGROUND_SEG,
    DEFAULT_OPTIONS,
    FINGER_TRAVEL,
    HOME_ARM_QPOS,
    PANDA_JOINT_LIMITS,
    PLAYTABLE_FIXTURES,
    PLAYTABLE_OBJECTS,
    PLAYTABLE_SEG,
    RLBENCH_FIXTURES,
    RLBENCH_OBJECTS,
    RLBENCH_SEG,
    ROBOT_SEG,
    SCENE_NAMES,
    PhysicsOptions,
    scene_xml,
)


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene and the ids the controller, tasks and camera need.

    Hashable by identity (`load_scene` caches one per name and options), so it can be a static
    argument of `jax.jit`.
    """

    name: str
    options: PhysicsOptions
    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    arm_qpos_adr: np.ndarray  # [7] int32, qpos addresses of joint1..joint7
    arm_dof_adr: np.ndarray  # [7] int32, dof addresses of joint1..joint7
    arm_actuators: np.ndarray  # [7] int32, actuator ids of joint1..joint7
    arm_limits: np.ndarray  # [7, 2] float32 joint ranges (rad)
    gripper_actuator: int  # ctrl = opening of each finger (m), in [0, FINGER_TRAVEL]
    finger_qpos_adr: np.ndarray  # [2] int32 (left, right)
    ee_site: int  # site between the finger pads; its z axis points out of the fingers
    hand_body: int
    finger_pad_geoms: tuple[int, int]  # (left, right)
    cameras: tuple[str, ...]  # camera names, model order
    object_bodies: dict[str, int]  # free objects: body id
    object_qpos_adr: dict[str, int]  # free objects: first of 7 qpos (pos, quat wxyz)
    object_dof_adr: dict[str, int]  # free objects: first of 6 dofs
    fixture_qpos_adr: dict[str, int]  # articulated fixtures (drawer, slider, button, switch)
    fixture_ranges: dict[str, tuple[float, float]]  # their joint ranges
    mocap_ids: dict[str, int]  # static props posed per world through data.mocap_pos
    geom_object: np.ndarray  # [ngeom] int32 segmentation id of every geom
    object_names: tuple[str, ...]  # index = segmentation id; 0 background, 1 robot
    home_qpos: np.ndarray  # [nq] keyframe "home"
    home_ctrl: np.ndarray  # [nu]

    def seg_id(self, name: str) -> int:
        """Segmentation id of `name` (an entry of `object_names`)."""
        if name not in self.object_names:
            raise KeyError(f"{name!r} is not in scene {self.name!r}: {self.object_names}")
        return self.object_names.index(name)

    def geom_id(self, name: str) -> int:
        gid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)
        if gid < 0:
            raise KeyError(f"no geom {name!r} in scene {self.name!r}")
        return gid

    def body_id(self, name: str) -> int:
        bid = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise KeyError(f"no body {name!r} in scene {self.name!r}")
        return bid


def _ids(m: mujoco.MjModel, obj: mujoco.mjtObj, names: Sequence[str]) -> np.ndarray:
    out = [mujoco.mj_name2id(m, obj, n) for n in names]
    missing = [n for n, i in zip(names, out, strict=True) if i < 0]
    if missing:
        raise KeyError(f"{obj.name} not found in model: {missing}")
    return np.array(out, np.int32)


def _home_keyframe(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    qpos = m.qpos0.copy()
    arm_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, [f"joint{i}" for i in range(1, 8)])
    qpos[m.jnt_qposadr[arm_j]] = HOME_ARM_QPOS
    fingers = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, ["finger_left", "finger_right"])
    qpos[m.jnt_qposadr[fingers]] = FINGER_TRAVEL
    ctrl = np.zeros(m.nu)
    ctrl[_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"joint{i}" for i in range(1, 8)])] = HOME_ARM_QPOS
    ctrl[_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, ["gripper"])] = FINGER_TRAVEL
    return qpos, ctrl


def load_scene(name: str, options: PhysicsOptions | None = None) -> Scene:
    """Compile scene `name` for MuJoCo and MJX (impl="jax") and resolve its ids.

    `options` defaults to `DEFAULT_OPTIONS[name]`. Cached: the same arguments give the same
    `Scene` object (so jitted functions keyed on it compile once).
    """
    if name not in SCENE_NAMES:
        raise ValueError(f"unknown scene {name!r}; expected one of {SCENE_NAMES}")
    return _load_scene(name, DEFAULT_OPTIONS[name] if options is None else options)


@functools.cache
def _load_scene(name: str, options: PhysicsOptions) -> Scene:
    xml = scene_xml(name, options)
    spec = mujoco.MjSpec.from_string(xml)
    m0 = spec.compile()
    qpos, ctrl = _home_keyframe(m0)
    key = spec.add_key()
    key.name, key.qpos, key.ctrl = "home", qpos, ctrl
    m = spec.compile()

    seg_map = {"playtable": PLAYTABLE_SEG, "rlbench": RLBENCH_SEG}[name]
    objects = {"playtable": PLAYTABLE_OBJECTS, "rlbench": RLBENCH_OBJECTS}[name]
    fixtures = {"playtable": PLAYTABLE_FIXTURES, "rlbench": RLBENCH_FIXTURES}[name]
    object_names = (BACKGROUND_SEG, ROBOT_SEG, *seg_map)
    body_seg = np.zeros(m.nbody, np.int32)
    body_seg[_ids(m, mujoco.mjtObj.mjOBJ_BODY, ARM_BODIES)] = 1
    for seg, bodies in enumerate(seg_map.values(), start=2):
        body_seg[_ids(m, mujoco.mjtObj.mjOBJ_BODY, bodies)] = seg
    geom_object = body_seg[m.geom_bodyid].astype(np.int32)

    arm_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, [f"joint{i}" for i in range(1, 8)])
    finger_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, ["finger_left", "finger_right"])
    obj_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, objects)
    fix_j = _ids(m, mujoco.mjtObj.mjOBJ_JOINT, fixtures) if fixtures else np.zeros(0, np.int32)
    mocap_bodies = [m.body(b).name for b in range(m.nbody) if m.body_mocapid[b] >= 0]
    return Scene(
        name=name,
        options=options,
        mj_model=m,
        mjx_model=mjx.put_model(m, impl="jax"),
        arm_qpos_adr=m.jnt_qposadr[arm_j].astype(np.int32),
        arm_dof_adr=m.jnt_dofadr[arm_j].astype(np.int32),
        arm_actuators=_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, [f"joint{i}" for i in range(1, 8)]),
        arm_limits=PANDA_JOINT_LIMITS.astype(np.float32),
        gripper_actuator=int(_ids(m, mujoco.mjtObj.mjOBJ_ACTUATOR, ["gripper"])[0]),
        finger_qpos_adr=m.jnt_qposadr[finger_j].astype(np.int32),
        ee_site=int(_ids(m, mujoco.mjtObj.mjOBJ_SITE, ["ee"])[0]),
        hand_body=int(_ids(m, mujoco.mjtObj.mjOBJ_BODY, ["hand"])[0]),
        finger_pad_geoms=tuple(
            int(g) for g in _ids(m, mujoco.mjtObj.mjOBJ_GEOM, ["pad_left", "pad_right"])
        ),
        cameras=tuple(m.camera(c).name for c in range(m.ncam)),
        object_bodies={o: int(m.jnt_bodyid[j]) for o, j in zip(objects, obj_j, strict=True)},
        object_qpos_adr={o: int(m.jnt_qposadr[j]) for o, j in zip(objects, obj_j, strict=True)},
        object_dof_adr={o: int(m.jnt_dofadr[j]) for o, j in zip(objects, obj_j, strict=True)},
        fixture_qpos_adr={f: int(m.jnt_qposadr[j]) for f, j in zip(fixtures, fix_j, strict=True)},
        fixture_ranges={
            f: (float(m.jnt_range[j, 0]), float(m.jnt_range[j, 1]))
            for f, j in zip(fixtures, fix_j, strict=True)
        },
        mocap_ids={b: int(m.body_mocapid[m.body(b).id]) for b in mocap_bodies},
        geom_object=geom_object,
        object_names=object_names,
        home_qpos=qpos,
        home_ctrl=ctrl,
    )


def contact_pairs(m: mujoco.MjModel) -> list[tuple[str, str]]:
    """The geom pairs MJX checks every step (after contype/conaffinity and parent filtering)."""
    from mujoco.mjx._src import collision_driver  # the pair enumeration MJX itself uses

    return [(m.geom(g1).name, m.geom(g2).name) for g1, g2, _ in collision_driver.geom_pairs(m)]


def contact_slots(m: mujoco.MjModel, capped: bool = True) -> int:
    """Contacts MJX carries per step: the sum over candidate pairs of the contacts their collision
    function emits (plane-box and box-box 4, capsule-box 2, others 1), then, if `capped`, limited
    to the `max_contact_points` numeric. Each contact is 4 constraint rows (pyramidal, condim 3).
    """
    from mujoco.mjx._src import collision_driver

    if capped:
        return int(len(collision_driver.make_condim(m)))
    total = 0
    for g1, g2, _ in collision_driver.geom_pairs(m):
        types = (m.geom_type[g1], m.geom_type[g2])
        total += collision_driver._COLLISION_FUNC[types].ncon  # noqa: SLF001
    return total


def home_data(scene: Scene) -> mjx.Data:
    """An mjx.Data at the home keyframe, forward-propagated (positions, contacts) on the host."""
    m = scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d, impl="jax")
