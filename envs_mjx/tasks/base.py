"""Scene-level task environments: one MJX scene, many tasks, one compiled step.

A task is a reset distribution + a fixed instruction + a success predicate (+ a scripted expert,
`envs_mjx.experts`) over the *same* compiled scene. `SceneTaskEnv` holds every task of a scene;
the current task is `info["task_id"]` (int32 []), a traced value, so `step` is the same program for
every task, and tasks switch mid-episode without a reset (`set_task`, for CALVIN chains):

    env = PlaytableEnv(PlaytableConfig(task="open_drawer"))   # or envs_mjx.make("calvin/...")
    state = env.reset(rng)                     # the config's task (a random one if task=None)
    state = env.reset_task(rng, task_id)       # any task, task_id traced: one program for all
    state = env.step(state, action)            # action: f32 [7], absolute ee pose + gripper
    state = env.set_task(state, task_id)       # next subtask of a chain; re-snapshots the start
    sym = env.symbolic_state(state)            # {"drawer": int32 [], ...}, to sample chains

What compiles once per scene (per config other than `task`): `step` (control, physics, toggles,
every task's predicate, rendering), `reset_task`, `set_task`. `reset(rng)` bakes the config's task
id in as a constant, so it compiles once per task name; the registered `<scene>/<task>` envs are
such fixed-task views of the scene env. Their `step` programs are identical, but each env object
jitted separately traces again (the persistent compilation cache then skips the XLA compile).

State conventions (on top of `envs_mjx.env`):

* `info["task_id"]` int32 [], `info["task_steps"]` int32 [] (control steps since the (sub)task
  started), `info["start"]`: the `snapshot` of the state when the (sub)task started (qpos, body
  poses, the ee pose, the symbolic state, which holds the scene's flags); success is measured
  against it, as CALVIN does.
  `info["camera_jitter"]` [V, 4, 4] per episode when rendering.
* `metrics`: the scene's named terms (`terms`, fixed keys for the whole scene), then
  `success/<task>` for *every* task of the scene (each against the start snapshot), and
  `success` = the current task's. Plus `diverged` from `MjxEnv`.
* obs: `proprio` f32 [16] = ee pose as an absolute action [7] (xyz, extrinsic XYZ euler, gripper
  opening in [0, 1]) | finger joint positions [2] (m) | arm joint positions [7] (rad); and when
  `views` is not empty, `rgb/<view>`, `depth/<view>`, `seg/<view>`, `K/<view>`, `cam2world/<view>`.

A scene subclass implements three hooks (pure, one world, `task_id` traced):

* `reset_scene(rng, task_id) -> (mjx.Data, info)`: the reset distribution of the task, sampled so
  that its preconditions hold (qpos/ctrl set; `reset_task` then computes positions and contacts,
  `positions`). The info dict holds the scene's own state (toggles, per-episode colours as
  `info["geom_rgba"]`, ...).
* `symbolic(data, info) -> Sym`: the symbolic scene state, int32 [] per key (fixed keys).
* `task_success(data, info) -> {task name: bool []}` for every task, against `info["start"]`.

and may override `terms`, `snapshot`, `geom_rgba`, `update_info` (call `super().update_info`).
"""

import abc
import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import camera as camlib
from envs_mjx.control import ControlConfig, control_step, ee_action
from envs_mjx.env import RESET_DATA, MjxEnv, MjxEnvConfig, Obs, State, split_views, strongly_typed
from envs_mjx.registry import register
from envs_mjx.scene import Scene

Sym = dict[str, Any]  # symbolic scene state: key -> int (int32 [] in JAX, or numpy / Python ints)
PROPRIO_SIZE = 16  # ee action [7] | finger qpos [2] | arm qpos [7]


# ------------------------------------------------------------------------------------- tasks


@dataclasses.dataclass(frozen=True, eq=False)
class TaskSpec:
    """A task's metadata. Preconditions and effects are over the symbolic state (`Sym`).

    `requires` maps a symbolic key to the values it may take for the task to be feasible;
    `precondition_fn` adds a condition that `requires` cannot say (e.g. "some block is grasped").
    `effects` are the symbolic values the task sets on success (`effect_fn` for the rest), so that
    evaluation chains can be sampled symbolically, as CALVIN does. All of these work on Python /
    numpy ints (host-side chain sampling) and on JAX arrays alike.
    """

    name: str  # registered as "<prefix>/<name>", e.g. "calvin/open_drawer"
    category: str  # tasks of one category never follow each other in a chain
    instruction: str  # the fixed language instruction
    requires: Mapping[str, tuple[int, ...]] = dataclasses.field(default_factory=dict)
    effects: Mapping[str, int] = dataclasses.field(default_factory=dict)
    precondition_fn: Callable[[Sym], Any] | None = None
    effect_fn: Callable[[Sym], Sym] | None = None

    def precondition(self, sym: Sym) -> Any:
        """Whether the task can start from symbolic state `sym` (a bool, or a bool array)."""
        ok = True
        for key, allowed in self.requires.items():
            hit = False
            for value in allowed:
                hit = hit | (sym[key] == value)
            ok = ok & hit
        if self.precondition_fn is not None:
            ok = ok & self.precondition_fn(sym)
        return ok

    def apply_effects(self, sym: Sym) -> Sym:
        """The symbolic state expected after the task succeeds from `sym`."""
        out = {**sym, **self.effects}
        return self.effect_fn(out) if self.effect_fn is not None else out


# ------------------------------------------------------------------------------------ config


@dataclasses.dataclass(frozen=True)
class SceneTaskConfig(MjxEnvConfig):
    """Fields shared by the scene task environments (a scene's config subclasses this)."""

    task: str | None = None  # the task `reset` starts; None: a uniformly random task per episode
    views: tuple[str, ...] = ("front", "wrist")  # rendered camera views; () = no images
    image_size: tuple[int, int] = (128, 128)  # (H, W) of every view
    camera_jitter: bool = True  # a small random camera pose offset per episode (randomisation)
    randomize: bool = True  # randomise object poses and colours at reset (False: nominal scene)
    control: ControlConfig = ControlConfig()  # IK control (30 Hz, 8 x 1/240 s physics)
    contact_tol: float = 2e-3  # m: geoms closer than this count as touching in predicates

    def __post_init__(self):
        super().__post_init__()
        if isinstance(self.views, str):
            raise ValueError(f"views must be a tuple of camera names, got {self.views!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"image_size must be (H, W) >= 1, got {self.image_size}")
        if not self.contact_tol >= 0:
            raise ValueError(f"contact_tol must be >= 0, got {self.contact_tol}")


# -------------------------------------------------------------------------------- contacts


def contact_groups(
    data: mjx.Data, geom_group: np.ndarray, num_groups: int, tol: float = 2e-3
) -> jax.Array:
    """Which groups of geoms touch: bool [G, G], symmetric, from `data`'s contacts.

    geom_group: [ngeom] int, the group of each geom (-1: ignored). A contact counts when its
    distance is below `tol` (negative = penetration). One scatter per step serves every predicate.
    """
    contact = getattr(data, "_impl", data).contact
    geom_group = jnp.asarray(geom_group, jnp.int32)
    g1, g2 = geom_group[contact.geom1], geom_group[contact.geom2]
    active = (contact.dist < tol) & (g1 >= 0) & (g2 >= 0)
    g1, g2 = jnp.where(active, g1, num_groups), jnp.where(active, g2, num_groups)
    hit = jnp.zeros((num_groups + 1, num_groups + 1), bool).at[g1, g2].set(True)
    hit = hit[:num_groups, :num_groups]
    return hit | hit.T


# ----------------------------------------------------------------------------- rotations


def quat_to_mat(quat: jax.Array) -> jax.Array:
    """Unit quaternion(s) [..., 4] (w, x, y, z; MuJoCo order) -> rotation matrices [..., 3, 3]."""
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def yaw_quat(yaw: jax.Array) -> jax.Array:
    """Rotation(s) about world z by `yaw` [...] as quaternions [..., 4] (w, x, y, z)."""
    zero = jnp.zeros_like(yaw)
    return jnp.stack([jnp.cos(yaw / 2), zero, zero, jnp.sin(yaw / 2)], -1)


def wrap_angle(angle: jax.Array) -> jax.Array:
    """Angles wrapped to [-pi, pi)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


# ----------------------------------------------------------------------------------- the env


class SceneTaskEnv(MjxEnv, abc.ABC):
    """All tasks of one scene behind one compiled step. See the module docstring."""

    config: SceneTaskConfig

    def __init__(self, scene: Scene, tasks: Sequence[TaskSpec], config: SceneTaskConfig):
        names = [t.name for t in tasks]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"{type(self).__name__}: task names must be unique, got {names}")
        if config.task is not None and config.task not in names:
            raise ValueError(
                f"{type(self).__name__}: unknown task {config.task!r}; tasks: {', '.join(names)}"
            )
        if unknown := set(config.views) - set(scene.cameras):
            raise ValueError(f"unknown views {sorted(unknown)}; scene cameras: {scene.cameras}")
        super().__init__(scene.mj_model, config, mjx_model=scene.mjx_model, action_size=7)
        self.scene = scene
        self.tasks = tuple(tasks)
        self.camera = None
        if config.views:
            height, width = config.image_size
            cam_cfg = camlib.CameraConfig(cameras=tuple(config.views), height=height, width=width)
            self.camera = cam_cfg.create(scene.mj_model, scene.geom_object)

    # -------------------------------------------------------------------------- task table

    @property
    def task_names(self) -> tuple[str, ...]:
        return tuple(t.name for t in self.tasks)

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    def task_id(self, name: str) -> int:
        """Index of task `name` (the value of `info["task_id"]`)."""
        if name not in self.task_names:
            raise KeyError(f"unknown task {name!r}; tasks: {', '.join(self.task_names)}")
        return self.task_names.index(name)

    def task(self, task: int | str) -> TaskSpec:
        return self.tasks[self.task_id(task) if isinstance(task, str) else task]

    @property
    def dt(self) -> float:
        return 1.0 / self.config.control.control_hz

    # ------------------------------------------------------------------- hooks (per scene)

    @abc.abstractmethod
    def reset_scene(self, rng: jax.Array, task_id: jax.Array) -> tuple[mjx.Data, dict]:
        """Data (before `mjx.forward`) and scene info for a new episode of task `task_id`."""

    @abc.abstractmethod
    def symbolic(self, data: mjx.Data, info: dict) -> Sym:
        """The symbolic scene state: a fixed dict of int32 [] values."""

    @abc.abstractmethod
    def task_success(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        """Success of every task (keys: `task_names`), each against `info["start"]`."""

    def terms(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        """Extra named scalar terms reported as metrics (fixed keys for the scene)."""
        del data, info
        return {}

    def snapshot(self, data: mjx.Data, info: dict) -> dict[str, Any]:
        """What `info["start"]` keeps of the state at a (sub)task start. Subclasses may add keys
        (e.g. the scene's toggles) but must keep these."""
        return {
            "qpos": data.qpos,  # [nq]
            "xpos": data.xpos,  # [nbody, 3] body positions
            "xquat": data.xquat,  # [nbody, 4] body orientations (w, x, y, z)
            "ee": ee_action(self.scene, data),  # [7] the ee pose as an absolute action
            "sym": self.symbolic(data, info),
        }

    def geom_rgba(self, data: mjx.Data, info: dict) -> jax.Array:
        """[ngeom, 4] render colours: `info["geom_rgba"]` if the scene keeps one, else the
        model's. Override to recolour geoms from state (lights, LEDs)."""
        del data
        if "geom_rgba" in info:
            return info["geom_rgba"]
        return jnp.asarray(self.camera.geom_rgba)

    # ------------------------------------------------------------------- MjxEnv hooks

    def control(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        return control_step(self.scene, data, action, self.config.control)

    def update_info(self, prev_data: mjx.Data, data: mjx.Data, info: dict) -> dict:
        del prev_data, data
        return {**info, "task_steps": info["task_steps"] + 1}

    def observe(self, data: mjx.Data, info: dict) -> Obs:
        del info
        scene = self.scene
        proprio = jnp.concatenate(
            [
                ee_action(scene, data),
                data.qpos[scene.finger_qpos_adr],
                data.qpos[scene.arm_qpos_adr],
            ]
        )
        return {"proprio": proprio.astype(jnp.float32)}

    def render(self, data: mjx.Data, info: dict) -> Obs:
        if self.camera is None:
            return {}
        rgba = self.geom_rgba(data, info)
        images = camlib.render(self.camera, self.model, data, rgba, info.get("camera_jitter"))
        return split_views(images, self.config.views)

    def metrics(self, data: mjx.Data, info: dict) -> dict[str, jax.Array]:
        success = self.task_success(data, info)
        if tuple(success) != self.task_names:
            raise ValueError(
                f"{type(self).__name__}.task_success must return every task in order "
                f"{self.task_names}, got {tuple(success)}"
            )
        flags = jnp.stack([jnp.asarray(success[n], bool) for n in self.task_names])
        out = dict(self.terms(data, info))
        out.update({f"success/{n}": success[n] for n in self.task_names})
        out["success"] = flags[info["task_id"]]
        return out

    # ---------------------------------------------------------------------- reset / tasks

    def reset(self, rng: jax.Array) -> State:
        """A new episode of the config's task (a uniformly random task if `task` is None)."""
        if self.config.task is None:
            rng, rng_task = jax.random.split(rng)
            task_id = jax.random.randint(rng_task, (), 0, self.num_tasks, jnp.int32)
        else:
            task_id = self.task_id(self.config.task)
        return self.reset_task(rng, task_id)

    def reset_task(self, rng: jax.Array, task_id: jax.Array | int) -> State:
        """A new episode of task `task_id` (int32 [], may be traced: one program for all)."""
        task_id = jnp.asarray(task_id, jnp.int32)
        if task_id.shape != ():
            raise ValueError(f"reset_task: task_id must be a scalar per world, got {task_id.shape}")
        rng_scene, rng_cam = jax.random.split(rng)
        data, info = self.reset_scene(rng_scene, task_id)
        data = strongly_typed(self.positions(data))
        info = {**info, "task_id": task_id, "task_steps": jnp.zeros((), jnp.int32)}
        if self.camera is not None:
            jitter = camlib.sample_jitter(self.camera, rng_cam)
            eye = jnp.broadcast_to(jnp.eye(4), jitter.shape)
            info["camera_jitter"] = jitter if self.config.camera_jitter else eye
        info["start"] = self.snapshot(data, info)
        obs = self._observe(data, info, render=True)
        metrics = self._metrics(data, info) | {"diverged": jnp.zeros((), jnp.float32)}
        info[RESET_DATA] = data
        zero = jnp.zeros((), jnp.float32)
        return strongly_typed(State(data, obs, zero, zero, metrics, info))

    def set_task(self, state: State, task_id: jax.Array | int) -> State:
        """Switch `state` (one world) to task `task_id` without a reset: the start snapshot is
        retaken from the current state, `task_steps` restarts at 0, `done` and `reward` are 0."""
        task_id = jnp.asarray(task_id, jnp.int32)
        if task_id.shape != ():
            raise ValueError(f"set_task: task_id must be a scalar per world, got {task_id.shape}")
        info = {k: v for k, v in state.info.items() if k != RESET_DATA}
        info |= {"task_id": task_id, "task_steps": jnp.zeros((), jnp.int32)}
        info["start"] = self.snapshot(state.data, info)
        metrics = self._metrics(state.data, info) | {"diverged": state.metrics["diverged"]}
        info[RESET_DATA] = state.info[RESET_DATA]
        zero = jnp.zeros((), jnp.float32)
        return strongly_typed(state.replace(reward=zero, done=zero, metrics=metrics, info=info))

    def positions(self, data: mjx.Data) -> mjx.Data:
        """Positions, cameras and contacts of `data` (what observations and predicates read).

        `reset_task` runs this instead of `mjx.forward`: the first `mjx.step` recomputes the
        rest, and skipping the constraint solve halves the reset's compile time.
        """
        m = self.model
        data = mjx.kinematics(m, data)
        data = mjx.com_pos(m, data)
        data = mjx.camlight(m, data)
        return mjx.collision(m, data)

    def symbolic_state(self, state: State) -> Sym:
        """The symbolic scene state of `state` (one world; vmap for a batch)."""
        return self.symbolic(state.data, state.info)


def register_tasks(
    prefix: str,
    factory: Callable[[SceneTaskConfig], SceneTaskEnv],
    config: SceneTaskConfig,
    tasks: Sequence[TaskSpec],
) -> tuple[str, ...]:
    """Register `<prefix>/<task>` for each task: `factory(replace(config, task=name))`."""
    names = []
    for t in tasks:
        register(f"{prefix}/{t.name}", factory, dataclasses.replace(config, task=t.name))
        names.append(f"{prefix}/{t.name}")
    return tuple(names)


def sample_chain(
    tasks: Sequence[TaskSpec], sym: Sym, rng: np.random.Generator, length: int = 5
) -> list[int] | None:
    """A CALVIN-style chain of `length` task indices from symbolic state `sym` (host side).

    Each task's precondition holds in the state the previous tasks' effects leave, and no two
    tasks of the chain share a category. A randomised depth-first search (uniform over tasks at
    each position among those that can still complete a chain); None if no chain exists.
    """
    sym = {k: int(v) for k, v in sym.items()}

    def extend(state: dict[str, int], chain: list[int], used: set[str]) -> list[int] | None:
        if len(chain) == length:
            return chain
        for i in rng.permutation(len(tasks)):
            task = tasks[int(i)]
            if task.category in used or not bool(task.precondition(state)):
                continue
            after = {k: int(v) for k, v in task.apply_effects(state).items()}
            found = extend(after, [*chain, int(i)], used | {task.category})
            if found is not None:
                return found
        return None

    return extend(sym, [], set())
