"""RLBench-like tasks on the `rlbench` scene, behind one compiled step (`SceneTaskEnv`):
`put_knife_on_chopping_board`, `take_umbrella_out_of_umbrella_stand` and `pick_up_cup` (20 colour
variations), with their reset distributions, success predicates and keyframe experts.

    env = envs_mjx.make("rlbench/pick_up_cup", variation=3)        # the green target cup
    env = envs_mjx.make("rlbench/pick_up_cup_unseen")              # a random unseen colour
    state = env.reset(rng)                       # info["variation"], info["target_colour"], ...
    state = env.reset_task(rng, task_id)         # any task (traced id): one program for all
    env.instruction("pick_up_cup", 3)            # "pick up the green cup"

The scripted experts are in `envs_mjx.tasks.rlbench_expert`.

Variations (RLBench's own scheme): `pick_up_cup` has one variation per colour of `PALETTE`
(RLBench's 20 named colours); variation k paints the target cup `PALETTE[k]` and the distractor
cup another colour of the same split. `SEEN_VARIATIONS` (0-9) are for training (the paper trains
on variation 0), `UNSEEN_VARIATIONS` (10-19) never appear in a seen episode, neither as the target
nor as the distractor, so the "unseen cup" column measures colours a policy has never seen. The
knife and umbrella tasks have one variation (0), as in RLBench. `variation=None` draws the
variation per episode from `variation_set` ("seen", "unseen", "all").

Reset distribution (`randomize=True`; False gives the authored layout): the arm at home; the
cups anywhere in a region left of the robot, 15 cm or more apart, turned up to 45 deg; the knife
in front, turned up to 0.4 rad; the chopping board (a mocap prop) on the right, up to 0.25 rad;
the umbrella stand (mocap) far left, any turn (it is square), its umbrella leaning into a random
corner. The regions keep every footprint apart. Colours
(`info["geom_rgba"]`): the cups from PALETTE as above, the board, knife handle, canopy and stand
from small nuisance palettes; cameras get the base env's per-episode jitter.

Success predicates (against `info["start"]`, the state at the task's start), every term a metric:

* knife: `knife_on_board` - the knife's three axis points (handle, midpoint, blade) lie in the
  board's success volume, the board's footprint (in the board frame) from 5 mm below its top to
  `board_volume_height` above; `knife_released` - neither finger pad touches the knife.
* umbrella: `umbrella_out_of_stand` - none of 15 points along the umbrella's axis (tip to handle
  top) lies in the stand's volume (its outer footprint, table to rim, in the stand frame).
* cup: `cup_out_of_start` - the cup's origin (its base centre) left its start volume, a world
  box of +-5 cm about the start base centre up to `cup_lift` above it; `cup_grasped` - both finger
  pads touch the target cup and it is off the table by more than 1 cm.
  `distractor_grasped` (both pads on the other cup) is reported but not part of success.

Deviations from RLBench, by design: the objects are primitives (the cups are square tubes, the
umbrella a capsule stack); success volumes are AABB tests in the fixture's frame instead of
proximity sensors; the knife volume tests three points of the knife's axis, not its whole mesh.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import mjcf
from envs_mjx import scene as scene_lib
from envs_mjx.control import home_action
from envs_mjx.registry import register
from envs_mjx.tasks.base import (
    SceneTaskConfig,
    SceneTaskEnv,
    Sym,
    TaskSpec,
    contact_groups,
    quat_to_mat,
    register_tasks,
    yaw_quat,
)

# RLBench's colour list (rlbench/const.py), in its order: variation k of pick_up_cup is colour k.
PALETTE: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("red", (1.0, 0.0, 0.0)),
    ("maroon", (0.5, 0.0, 0.0)),
    ("lime", (0.0, 1.0, 0.0)),
    ("green", (0.0, 0.5, 0.0)),
    ("blue", (0.0, 0.0, 1.0)),
    ("navy", (0.0, 0.0, 0.5)),
    ("yellow", (1.0, 1.0, 0.0)),
    ("cyan", (0.0, 1.0, 1.0)),
    ("magenta", (1.0, 0.0, 1.0)),
    ("silver", (0.75, 0.75, 0.75)),
    ("gray", (0.5, 0.5, 0.5)),
    ("orange", (1.0, 0.5, 0.0)),
    ("olive", (0.5, 0.5, 0.0)),
    ("purple", (0.5, 0.0, 0.5)),
    ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)),
    ("violet", (0.5, 0.0, 1.0)),
    ("rose", (1.0, 0.0, 0.5)),
    ("black", (0.0, 0.0, 0.0)),
    ("white", (1.0, 1.0, 1.0)),
)
COLOUR_NAMES = tuple(name for name, _ in PALETTE)
SEEN_VARIATIONS = tuple(range(10))  # training colours (red .. silver)
UNSEEN_VARIATIONS = tuple(range(10, 20))  # held-out colours (gray .. white)
VARIATION_SETS = {
    "seen": SEEN_VARIATIONS,
    "unseen": UNSEEN_VARIATIONS,
    "all": SEEN_VARIATIONS + UNSEEN_VARIATIONS,
}

# Nuisance colours (domain randomisation) of the other props.
_BOARD_COLOURS = ((0.8, 0.62, 0.38), (0.7, 0.5, 0.3), (0.88, 0.74, 0.52), (0.6, 0.42, 0.26))
_KNIFE_HANDLE_COLOURS = ((0.12, 0.12, 0.12), (0.35, 0.2, 0.1), (0.1, 0.15, 0.3), (0.4, 0.05, 0.05))
_CANOPY_COLOURS = ((0.1, 0.45, 0.3), (0.1, 0.1, 0.4), (0.45, 0.1, 0.15), (0.25, 0.25, 0.28))
_STAND_COLOURS = ((0.4, 0.4, 0.45), (0.3, 0.3, 0.3), (0.55, 0.5, 0.45))

TASKS = (
    TaskSpec(
        name="put_knife_on_chopping_board",
        category="place",
        instruction="put the knife on the chopping board",
        requires={"knife_on_board": (0,)},
        effects={"knife_on_board": 1},
    ),
    TaskSpec(
        name="take_umbrella_out_of_umbrella_stand",
        category="remove",
        instruction="take the umbrella out of the umbrella stand",
        requires={"umbrella_in_stand": (1,)},
        effects={"umbrella_in_stand": 0},
    ),
    TaskSpec(
        name="pick_up_cup",
        category="pick",
        # A template: `instruction(task, variation)` formats it; an env with a fixed variation
        # carries the formatted one in its own task specs (`env.task("pick_up_cup")`).
        instruction="pick up the {colour} cup",
        requires={"cup_on_table": (1,)},
        effects={"cup_on_table": 0},
    ),
)
TASK_NAMES = tuple(t.name for t in TASKS)
KNIFE, UMBRELLA, CUP = range(3)  # task ids
NUM_VARIATIONS = {"put_knife_on_chopping_board": 1, "take_umbrella_out_of_umbrella_stand": 1,
                  "pick_up_cup": len(PALETTE)}  # fmt: skip

# Object geometry, from the scene (metres, object frames).
BOARD_HALF = (0.12, 0.08, 0.01)  # the chopping board box; its top is at 2 * BOARD_HALF[2]
KNIFE_AXIS = (-0.04, 0.07, 0.17)  # knife-frame x of the handle, midpoint and blade points tested
KNIFE_GRASP_X = 0.04  # knife-frame x the expert grips (near the centre of mass at 0.048)
KNIFE_HALF_HEIGHT = 0.01  # the handle's half height: its axis is this high above the knife origin
STAND_HALF = 0.057  # outer half width of the umbrella stand
UMBRELLA_LENGTH = 0.35  # tip (umbrella origin) to the top of the handle, along its z axis
UMBRELLA_GRASP_Z = 0.31  # umbrella-frame z the expert grips (the handle spans 0.285 .. 0.35)
CUP_WALL_OFFSET = mjcf.CUP_HALF - mjcf.CUP_WALL  # cup centre -> a wall's mid-plane

# Reset layout (world frame, see envs_mjx.scene): regions whose footprints never overlap, at any
# turn in range (cups: y >= -0.05; knife: -0.28 <= y <= -0.07; board: y <= -0.30; stand: y >= 0.27).
_CUP_REGION = ((0.30, 0.0), (0.55, 0.19))  # both cups' base centres
_CUP_MIN_DISTANCE = 0.15  # between the cups' centres: the pads never brush the other cup
_KNIFE_REGION = ((0.28, -0.19), (0.44, -0.16))  # the knife's origin (the handle's back half)
_KNIFE_YAW = 0.4
_BOARD_REGION = ((0.36, -0.47), (0.46, -0.41))
_BOARD_YAW = 0.25
_STAND_REGION = ((0.45, 0.35), (0.55, 0.42))
_UMBRELLA_TIP_OFFSET = 0.01  # m: the umbrella's tip lies within this of the stand's centre
# The umbrella starts leaning into a corner of its stand, its canopy (radius 2.6 cm) touching
# both walls' rims (inner half width 4.5 cm, 15 cm high): near rest. (One started upright or
# leaning on a single wall tips and slides toward a corner for seconds. Even cornered, its tip
# creeps under MuJoCo's soft friction: left alone, the lean grows from ~10 to ~30 deg over 20 s,
# the umbrella never leaving the stand; the expert follows the handle.)
_CANOPY_CORNER = 0.045 - 0.026  # m: canopy axis -> each wall at the rim, stand frame


def _leaning_umbrella(stand: jax.Array, corner: jax.Array, tip: jax.Array):
    """(position [3], quaternion [4]) of the umbrella leaning into stand corner `corner` (0-3)
    with its tip at `tip` [2] (stand frame, from the centre). stand: (x, y, yaw)."""
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])[corner]
    c, s = jnp.cos(stand[2]), jnp.sin(stand[2])
    rot = jnp.array([[c, -s], [s, c]])
    lean = rot @ (signs * _CANOPY_CORNER - tip)  # tip -> canopy axis at the rim, world frame
    rim = mjcf.UMBRELLA_STAND_HEIGHT
    tilt = jnp.arctan2(jnp.linalg.norm(lean), rim)
    heading = jnp.arctan2(lean[1], lean[0])
    axis = jnp.stack([-jnp.sin(heading), jnp.cos(heading), 0.0 * heading])
    quat = jnp.concatenate([jnp.cos(tilt / 2)[None], jnp.sin(tilt / 2) * axis])
    # The shaft's tip is a hemisphere of radius 8 mm: tilted, its centre sits lower.
    pos = jnp.append(stand[:2] + rot @ tip, 0.008 * (1.0 - jnp.cos(tilt)))
    return pos, quat


@dataclasses.dataclass(frozen=True)
class RLBenchConfig(SceneTaskConfig):
    """The RLBench-like scene's task config (see the module docstring for the predicates)."""

    variation: int | None = 0  # pick_up_cup colour index into PALETTE; None: drawn per episode
    variation_set: str = "seen"  # where `variation=None` draws from: seen / unseen / all
    board_volume_height: float = 0.04  # m above the board's top that counts as "on the board"
    cup_lift: float = 0.05  # m: height of the cup's start volume it must be lifted out of

    def __post_init__(self):
        super().__post_init__()
        if self.variation_set not in VARIATION_SETS:
            raise ValueError(
                f"variation_set must be one of {tuple(VARIATION_SETS)}, got {self.variation_set!r}"
            )
        if self.variation is not None:
            limit = len(PALETTE) if self.task in (None, "pick_up_cup") else 1
            if not 0 <= self.variation < limit:
                raise ValueError(
                    f"variation {self.variation} out of range for task {self.task!r}: "
                    f"expected 0..{limit - 1} (or None to draw one per episode)"
                )
        if not (self.board_volume_height > 0 and self.cup_lift > 0):
            raise ValueError(f"board_volume_height and cup_lift must be > 0 in {self}")


# Contact groups for `contact_groups`: one scatter per step serves every predicate.
_G_PAD_L, _G_PAD_R, _G_TARGET, _G_DISTRACTOR, _G_KNIFE, _G_UMBRELLA = range(6)
_NUM_GROUPS = 6


def instruction(task: int | str, variation: int = 0) -> str:
    """The language instruction of `task` (name or id) in colour variation `variation`."""
    spec = TASKS[TASK_NAMES.index(task) if isinstance(task, str) else int(task)]
    if not 0 <= int(variation) < NUM_VARIATIONS[spec.name]:
        raise ValueError(
            f"task {spec.name!r} has variations 0..{NUM_VARIATIONS[spec.name] - 1}, got {variation}"
        )
    return spec.instruction.format(colour=COLOUR_NAMES[int(variation)])


def _uniform(rng: jax.Array, lo, hi) -> jax.Array:
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    return jax.random.uniform(rng, jnp.broadcast_shapes(lo.shape, hi.shape), jnp.float32, lo, hi)


def _yaw(rot: jax.Array) -> jax.Array:
    """Heading of a frame's x axis about world z (for upright frames)."""
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def wrap_half(angle: jax.Array) -> jax.Array:
    """Angles modulo pi into [-pi/2, pi/2): the parallel gripper is symmetric under a half turn."""
    return (angle + jnp.pi / 2) % jnp.pi - jnp.pi / 2


def _in_box(points: jax.Array, centre: jax.Array, rot: jax.Array, lo, hi) -> jax.Array:
    """bool [N]: points [N, 3] inside the box [lo, hi] of the frame (centre, rot)."""
    local = (points - centre) @ rot
    return jnp.all((local >= jnp.asarray(lo)) & (local <= jnp.asarray(hi)), axis=-1)


class RLBenchEnv(SceneTaskEnv):
    """The rlbench scene with its three tasks. See the module docstring.

    info (on top of `SceneTaskEnv`'s): `variation` int32 [], `target_colour` and
    `distractor_colour` int32 [] (indices into PALETTE), `geom_rgba` f32 [ngeom, 4].
    """

    config: RLBenchConfig

    def __init__(self, config: RLBenchConfig = RLBenchConfig()):
        scene = scene_lib.load_scene("rlbench")
        tasks = TASKS
        if config.variation is not None:  # a fixed variation: its instruction is fixed too
            variation = config.variation
            tasks = tuple(
                dataclasses.replace(
                    t, instruction=instruction(t.name, variation if i == CUP else 0)
                )
                for i, t in enumerate(TASKS)
            )
        super().__init__(scene, tasks, config)
        m = scene.mj_model
        body_geoms = lambda name: np.flatnonzero(m.geom_bodyid == scene.body_id(name))  # noqa: E731
        props = ("target_cup", "distractor_cup", "knife", "chopping_board", "umbrella",
                 "umbrella_stand")  # fmt: skip
        self._geoms = {name: body_geoms(name) for name in props}
        groups = np.full(m.ngeom, -1, np.int32)
        groups[scene.finger_pad_geoms[0]] = _G_PAD_L
        groups[scene.finger_pad_geoms[1]] = _G_PAD_R
        for name, group in (("target_cup", _G_TARGET), ("distractor_cup", _G_DISTRACTOR),
                            ("knife", _G_KNIFE), ("umbrella", _G_UMBRELLA)):  # fmt: skip
            groups[self._geoms[name]] = group
        self._contact_group = groups
        # The colours the camera renders by default (material colours resolved), recoloured per
        # episode by `_colours`.
        camera_rgba = None if self.camera is None else self.camera.geom_rgba
        self._base_rgba = np.array(m.geom_rgba if camera_rgba is None else camera_rgba, np.float32)
        self._knife_handle = scene.geom_id("knife_handle")
        self._canopy = scene.geom_id("umbrella_canopy")
        home = home_action(scene)
        home[3:6] = (np.pi, 0.0, 0.0)  # the same pose, with roll on the branch the experts use
        self.home_action = home  # [7] absolute action holding the home pose, gripper open

    # --------------------------------------------------------------------------- variations

    def num_variations(self, task: int | str) -> int:
        return NUM_VARIATIONS[self.task(task).name]

    def instruction(self, task: int | str, variation: int = 0) -> str:
        """The instruction of `task` in `variation` (host side, e.g. for a dataset)."""
        return instruction(self.task(task).name, variation)

    def _sample_variation(self, rng: jax.Array, task_id: jax.Array) -> jax.Array:
        if self.config.variation is not None:
            variation = jnp.asarray(self.config.variation, jnp.int32)
        else:
            choices = jnp.asarray(VARIATION_SETS[self.config.variation_set], jnp.int32)
            variation = jax.random.choice(rng, choices)
        return jnp.where(task_id == CUP, variation, 0).astype(jnp.int32)

    def _cup_colours(self, rng: jax.Array, task_id: jax.Array, variation: jax.Array):
        """(target, distractor) palette indices. pick_up_cup: the variation's colour and another
        of the same split; other tasks: two distinct seen colours (random unless randomising is
        off). Unseen colours appear only in unseen pick_up_cup episodes."""
        rng_t, rng_d = jax.random.split(rng)
        unseen = (task_id == CUP) & (variation >= len(SEEN_VARIATIONS))
        split = jnp.where(unseen, len(SEEN_VARIATIONS), 0)
        size = len(SEEN_VARIATIONS)
        if self.config.randomize:
            other_target = jax.random.randint(rng_t, (), 0, size)
            shift = jax.random.randint(rng_d, (), 1, size)  # never 0: distinct from the target
        else:
            other_target, shift = jnp.zeros((), jnp.int32), jnp.ones((), jnp.int32)
        target = jnp.where(task_id == CUP, variation, other_target)
        distractor = split + (target - split + shift) % size
        return target.astype(jnp.int32), distractor.astype(jnp.int32)

    # ------------------------------------------------------------------------- reset layout

    def _layout(self, rng: jax.Array) -> dict[str, jax.Array]:
        """Poses of the props: {name: (x, y, yaw)}, the umbrella's as position and quaternion."""
        keys = jax.random.split(rng, 10)
        # Cups: the first of 16 candidate pairs that lies far enough apart.
        lo, hi = _CUP_REGION
        xy = jax.random.uniform(keys[0], (16, 2, 2), jnp.float32, jnp.array(lo), jnp.array(hi))
        apart = jnp.linalg.norm(xy[:, 0] - xy[:, 1], axis=-1) > _CUP_MIN_DISTANCE
        fallback = jnp.array([[0.33, 0.0], [0.52, 0.18]], jnp.float32)
        cups = jnp.where(jnp.any(apart), xy[jnp.argmax(apart)], fallback)
        cup_yaw = _uniform(keys[1], -jnp.pi / 4, jnp.pi / 4 * jnp.ones(2))
        stand = jnp.append(
            _uniform(keys[6], *_STAND_REGION), _uniform(keys[9], -jnp.pi / 4, jnp.pi / 4)
        )
        corner = jax.random.randint(keys[7], (), 0, 4)
        tip = _uniform(keys[8], -_UMBRELLA_TIP_OFFSET, _UMBRELLA_TIP_OFFSET * jnp.ones(2))
        umbrella_pos, umbrella_quat = _leaning_umbrella(stand, corner, tip)
        return {
            "target_cup": jnp.append(cups[0], cup_yaw[0]),
            "distractor_cup": jnp.append(cups[1], cup_yaw[1]),
            "knife": jnp.append(_uniform(keys[2], *_KNIFE_REGION), _uniform(keys[3], -_KNIFE_YAW,
                                                                             _KNIFE_YAW)),
            "chopping_board": jnp.append(_uniform(keys[4], *_BOARD_REGION),
                                         _uniform(keys[5], -_BOARD_YAW, _BOARD_YAW)),
            "umbrella_stand": stand,
            "umbrella_pos": umbrella_pos,
            "umbrella_quat": umbrella_quat,
        }  # fmt: skip

    def _nominal_layout(self) -> dict[str, jax.Array]:
        """The scene's authored poses (`randomize=False`)."""
        stand = jnp.array([0.5, 0.385, 0.0])
        umbrella_pos, umbrella_quat = _leaning_umbrella(stand, jnp.int32(0), jnp.zeros(2))
        return {
            "target_cup": jnp.array([0.42, 0.05, 0.0]),
            "distractor_cup": jnp.array([0.32, 0.2, 0.0]),
            "knife": jnp.array([0.36, -0.16, 0.3]),
            "chopping_board": jnp.array([0.41, -0.42, 0.0]),
            "umbrella_stand": stand,
            "umbrella_pos": umbrella_pos,
            "umbrella_quat": umbrella_quat,
        }

    def reset_scene(self, rng: jax.Array, task_id: jax.Array) -> tuple[mjx.Data, dict]:
        scene = self.scene
        rng_layout, rng_var, rng_cups, rng_dr = jax.random.split(rng, 4)
        layout = self._layout(rng_layout) if self.config.randomize else self._nominal_layout()
        qpos = jnp.asarray(scene.home_qpos, jnp.float32)
        for name in ("target_cup", "distractor_cup", "knife"):
            x, y, yaw = layout[name]
            adr = scene.object_qpos_adr[name]
            qpos = qpos.at[adr : adr + 7].set(jnp.concatenate([jnp.stack([x, y, 0.0 * x]),
                                                               yaw_quat(yaw)]))  # fmt: skip
        mocap_pos = jnp.zeros((self.model.nmocap, 3), jnp.float32)
        mocap_quat = jnp.zeros((self.model.nmocap, 4), jnp.float32)
        for name in ("chopping_board", "umbrella_stand"):
            x, y, yaw = layout[name]
            i = scene.mocap_ids[name]
            mocap_pos = mocap_pos.at[i].set(jnp.stack([x, y, 0.0 * x]))
            mocap_quat = mocap_quat.at[i].set(yaw_quat(yaw))
        adr = scene.object_qpos_adr["umbrella"]
        qpos = qpos.at[adr : adr + 3].set(layout["umbrella_pos"])
        qpos = qpos.at[adr + 3 : adr + 7].set(layout["umbrella_quat"])
        data = self.make_data(
            qpos=qpos, ctrl=scene.home_ctrl, mocap_pos=mocap_pos, mocap_quat=mocap_quat
        )

        variation = self._sample_variation(rng_var, task_id)
        target, distractor = self._cup_colours(rng_cups, task_id, variation)
        info = {
            "variation": variation,
            "target_colour": target,
            "distractor_colour": distractor,
            "geom_rgba": self._colours(rng_dr, target, distractor),
        }
        return data, info

    def _colours(self, rng: jax.Array, target: jax.Array, distractor: jax.Array) -> jax.Array:
        """[ngeom, 4] per-episode render colours: the cups' palette colours and, when
        randomising, nuisance colours of the board, knife handle, umbrella and stand."""
        rgba = jnp.asarray(self._base_rgba)
        palette = jnp.asarray([c for _, c in PALETTE], jnp.float32)
        rgba = rgba.at[self._geoms["target_cup"], :3].set(palette[target])
        rgba = rgba.at[self._geoms["distractor_cup"], :3].set(palette[distractor])
        if not self.config.randomize:
            return rgba
        keys = jax.random.split(rng, 4)
        for key, geoms, choices in (
            (keys[0], self._geoms["chopping_board"], _BOARD_COLOURS),
            (keys[1], self._knife_handle, _KNIFE_HANDLE_COLOURS),
            (keys[2], self._canopy, _CANOPY_COLOURS),
            (keys[3], self._geoms["umbrella_stand"], _STAND_COLOURS),
        ):
            colour = jnp.asarray(choices, jnp.float32)[jax.random.randint(key, (), 0, len(choices))]
            rgba = rgba.at[geoms, :3].set(colour)
        return rgba

    # ----------------------------------------------------------------------------- predicates

    def _frame(self, data: mjx.Data, name: str) -> tuple[jax.Array, jax.Array]:
        """World position [3] and rotation [3, 3] of a free object or a mocap prop."""
        if name in self.scene.mocap_ids:
            i = self.scene.mocap_ids[name]
            quat = data.mocap_quat[i] / jnp.linalg.norm(data.mocap_quat[i])
            return data.mocap_pos[i], quat_to_mat(quat)
        body = self.scene.object_bodies[name]
        return data.xpos[body], data.xmat[body].reshape(3, 3)

    def _knife_points(self, data: mjx.Data) -> jax.Array:
        pos, rot = self._frame(data, "knife")
        local = jnp.array([[x, 0.0, KNIFE_HALF_HEIGHT / 2] for x in KNIFE_AXIS])
        return pos + local @ rot.T

    def _knife_on_board(self, data: mjx.Data) -> jax.Array:
        centre, rot = self._frame(data, "chopping_board")
        top = 2 * BOARD_HALF[2]
        lo = (-BOARD_HALF[0], -BOARD_HALF[1], top - 0.005)
        hi = (BOARD_HALF[0], BOARD_HALF[1], top + self.config.board_volume_height)
        return jnp.all(_in_box(self._knife_points(data), centre, rot, lo, hi))

    def _umbrella_in_stand(self, data: mjx.Data) -> jax.Array:
        pos, rot = self._frame(data, "umbrella")
        z = jnp.linspace(0.0, UMBRELLA_LENGTH, 15)
        points = pos + z[:, None] * rot[:, 2]
        centre, stand_rot = self._frame(data, "umbrella_stand")
        lo = (-STAND_HALF, -STAND_HALF, -0.01)
        hi = (STAND_HALF, STAND_HALF, mjcf.UMBRELLA_STAND_HEIGHT)
        return jnp.any(_in_box(points, centre, stand_rot, lo, hi))

    def symbolic(self, data: mjx.Data, info: dict) -> Sym:
        del info
        cup_z = data.xpos[self.scene.object_bodies["target_cup"], 2]
        return {
            "knife_on_board": self._knife_on_board(data).astype(jnp.int32),
            "umbrella_in_stand": self._umbrella_in_stand(data).astype(jnp.int32),
            "cup_on_table": (cup_z < 0.01).astype(jnp.int32),
        }

    def terms(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        """Every task's named terms (f32 []), the same keys for every task of the scene."""
        touch = contact_groups(data, self._contact_group, _NUM_GROUPS, self.config.contact_tol)
        start = info["start"]
        cup = self.scene.object_bodies["target_cup"]
        pos, start_pos = data.xpos[cup], start["xpos"][cup]
        lift = pos[2] - start_pos[2]
        half = 0.05
        out_of_start = ~_in_box(
            pos[None],
            start_pos,
            jnp.eye(3),
            (-half, -half, -half),
            (half, half, self.config.cup_lift),
        )[0]
        both = lambda g: touch[_G_PAD_L, g] & touch[_G_PAD_R, g]  # noqa: E731
        knife_touched = touch[_G_PAD_L, _G_KNIFE] | touch[_G_PAD_R, _G_KNIFE]
        terms = {
            "knife_on_board": self._knife_on_board(data),
            "knife_released": ~knife_touched,
            "umbrella_out_of_stand": ~self._umbrella_in_stand(data),
            "umbrella_lift": data.xpos[self.scene.object_bodies["umbrella"], 2]
            - start["xpos"][self.scene.object_bodies["umbrella"], 2],
            "cup_lift": lift,
            "cup_out_of_start": out_of_start,
            "cup_left_pad": touch[_G_PAD_L, _G_TARGET],
            "cup_right_pad": touch[_G_PAD_R, _G_TARGET],
            "cup_grasped": both(_G_TARGET) & (lift > 0.01),
            "distractor_grasped": both(_G_DISTRACTOR),
        }
        return {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}

    def task_success(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        t = self.terms(data, info)
        return {
            "put_knife_on_chopping_board": (t["knife_on_board"] > 0) & (t["knife_released"] > 0),
            "take_umbrella_out_of_umbrella_stand": t["umbrella_out_of_stand"] > 0,
            "pick_up_cup": (t["cup_out_of_start"] > 0) & (t["cup_grasped"] > 0),
        }


def _make(config: RLBenchConfig) -> RLBenchEnv:
    return RLBenchEnv(config)


RLBENCH_TASKS = register_tasks("rlbench", _make, RLBenchConfig(), TASKS)
# The paper's "unseen cup" column: pick_up_cup with a colour never seen in training.
register(
    "rlbench/pick_up_cup_unseen",
    _make,
    RLBenchConfig(task="pick_up_cup", variation=None, variation_set="unseen"),
)
RLBENCH_TASKS += ("rlbench/pick_up_cup_unseen",)
