"""Cheap environments for testing loops: `point_reach` (pure JAX) and `mjx_boxes` (tiny MJX).

`point_reach` stands in for the arm: a point (the end effector) tracks 7-DoF absolute targets
with the real env's action layout, so training and evaluation loops run without paying for a
physics compile. Its optional images come from an exact analytic ray caster
(`vla3d_jax.synthetic`) with the real env's keys and dtypes, so depth lifts to correct points.

`mjx_boxes` is the smallest useful physics env: a motor-driven spherical pusher (x, y slide
joints) and two free boxes on a plane. It exercises `MjxEnv` (divergence guard, substeps) at a
few seconds of compile.
"""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from envs_mjx.env import (
    Env,
    MjxEnv,
    MjxEnvConfig,
    Obs,
    State,
    as_metrics,
    check_action,
    strongly_typed,
)
from envs_mjx.registry import register
from vla3d_jax.geometry import intrinsics_from_fovy, look_at
from vla3d_jax.synthetic import BoxScene, render_boxes

ACTION_SIZE = 7  # the real env's layout: xyz target (m), 3 angles (rad), gripper openness [0, 1]


@dataclasses.dataclass(frozen=True)
class PointReachConfig:
    """A point tracking absolute 7-DoF targets towards a goal position."""

    workspace_low: tuple[float, float, float] = (-0.3, -0.3, 0.05)  # m; targets are clipped
    workspace_high: tuple[float, float, float] = (0.3, 0.3, 0.4)
    control_hz: float = 30.0  # control rate (CALVIN's)
    max_speed: float = 0.5  # m/s: how fast the point tracks its target, like an IK controller
    max_angular_speed: float = 3.0  # rad/s for each of the 3 tracked angles
    gripper_speed: float = 4.0  # openness units per second
    success_radius: float = 0.03  # m: success when the point is this close to the goal
    terminate_on_success: bool = True
    views: tuple[str, ...] = ()  # rendered views, of ("front", "wrist"); () = no images
    image_size: tuple[int, int] = (32, 32)  # (H, W) of every view
    fovy: float = 60.0  # vertical field of view, degrees
    render_on_step: bool = True  # `step` renders unless called with render=False

    def __post_init__(self):
        if unknown := set(self.views) - set(_CAMERAS):
            raise ValueError(f"unknown views {sorted(unknown)}; known: {sorted(_CAMERAS)}")
        if not all(lo < hi for lo, hi in zip(self.workspace_low, self.workspace_high, strict=True)):
            raise ValueError(f"workspace_low {self.workspace_low} must be < {self.workspace_high}")
        if min(self.image_size) < 1 or self.control_hz <= 0 or self.success_radius <= 0:
            raise ValueError(f"bad image_size / control_hz / success_radius in {self}")


# Seg ids: 0 is the table (and background), then the end-effector stand-in and the goal marker.
SEG_POINT, SEG_GOAL = 1, 2
_HALF_POINT, _HALF_GOAL = 0.03, 0.025  # m: half sizes of the cubes drawn for the point and goal
_TABLE_RGB = (0.55, 0.45, 0.35)
_POINT_RGB, _GOAL_RGB = (0.9, 0.9, 0.9), (0.2, 0.7, 0.25)


def _front_camera(pos: jax.Array) -> jax.Array:
    del pos  # a static view over the table; its whole image falls on the table plane
    return look_at(jnp.array([0.8, 0.0, 0.7]), jnp.array([0.0, 0.0, 0.1]))


def _wrist_camera(pos: jax.Array) -> jax.Array:
    # At the point, looking straight down; it sees out of its own cube (rays start inside it).
    return look_at(pos, pos - jnp.array([0.0, 0.0, 1.0]), jnp.array([1.0, 0.0, 0.0]))


_CAMERAS = {"front": _front_camera, "wrist": _wrist_camera}


def _wrap(angle: jax.Array) -> jax.Array:
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


class PointReach(Env):
    """`data` = {"pos": f32 [3], "rot": f32 [3], "gripper": f32 [1]}; `info["goal"]` f32 [3].

    obs: `proprio` f32 [7] (pos | rot | gripper, the action layout), `goal` f32 [3], and per
    view `rgb/<view>` uint8 [H, W, 3], `depth/<view>` f32 [H, W], `seg/<view>` int32 [H, W],
    `K/<view>` f32 [3, 3], `cam2world/<view>` f32 [4, 4]. metrics: `distance`, `success`.
    reward: -distance.
    """

    def __init__(self, config: PointReachConfig = PointReachConfig()):
        self.config = config
        self._low = np.asarray(config.workspace_low, np.float32)
        self._high = np.asarray(config.workspace_high, np.float32)

    @property
    def action_size(self) -> int:
        return ACTION_SIZE

    @property
    def dt(self) -> float:
        return 1.0 / self.config.control_hz

    def _sample(self, rng: jax.Array) -> jax.Array:
        return jax.random.uniform(rng, (3,), jnp.float32, self._low, self._high)

    def reset(self, rng: jax.Array) -> State:
        rng_pos, rng_rot, rng_goal = jax.random.split(rng, 3)
        data = {
            "pos": self._sample(rng_pos),
            "rot": jax.random.uniform(rng_rot, (3,), jnp.float32, -jnp.pi, jnp.pi),
            "gripper": jnp.ones((1,), jnp.float32),
        }
        info = {"goal": self._sample(rng_goal)}
        obs, metrics = self._observe(data, info, True), self._metrics(data, info)
        zero = jnp.zeros((), jnp.float32)
        return strongly_typed(State(data, obs, zero, zero, metrics, info))

    def step(self, state: State, action: jax.Array, render: bool | None = None) -> State:
        """One control step towards the absolute target `action`: f32 [7]."""
        action = check_action(action, ACTION_SIZE, self)
        cfg, data = self.config, state.data
        render = cfg.render_on_step if render is None else render
        delta = jnp.clip(action[:3], self._low, self._high) - data["pos"]
        distance = jnp.linalg.norm(delta)
        scale = jnp.minimum(1.0, cfg.max_speed * self.dt / jnp.maximum(distance, 1e-9))
        turn = jnp.clip(_wrap(action[3:6] - data["rot"]), *self._limits(cfg.max_angular_speed))
        grip = jnp.clip(action[6:], 0, 1) - data["gripper"]
        grip = jnp.clip(grip, *self._limits(cfg.gripper_speed))
        data = {
            "pos": data["pos"] + scale * delta,
            "rot": _wrap(data["rot"] + turn),
            "gripper": data["gripper"] + grip,
        }
        metrics = self._metrics(data, state.info)
        done = metrics["success"] if cfg.terminate_on_success else jnp.zeros((), jnp.float32)
        obs = {**state.obs, **self._observe(data, state.info, render)}
        return strongly_typed(State(data, obs, -metrics["distance"], done, metrics, state.info))

    def _limits(self, speed: float) -> tuple[float, float]:
        return -speed * self.dt, speed * self.dt

    def _metrics(self, data: dict, info: dict) -> dict[str, jax.Array]:
        distance = jnp.linalg.norm(data["pos"] - info["goal"])
        return as_metrics({"distance": distance, "success": distance < self.config.success_radius})

    def _observe(self, data: dict, info: dict, render: bool) -> Obs:
        proprio = jnp.concatenate([data["pos"], data["rot"], data["gripper"]])
        obs = {"proprio": proprio, "goal": info["goal"]}
        if render:
            for view in self.config.views:
                obs |= self._render(view, data["pos"], info["goal"])
        return obs

    def _render(self, view: str, pos: jax.Array, goal: jax.Array) -> Obs:
        height, width = self.config.image_size
        scene = BoxScene(
            box_min=jnp.stack([pos - _HALF_POINT, goal - _HALF_GOAL]),
            box_max=jnp.stack([pos + _HALF_POINT, goal + _HALF_GOAL]),
            box_rgb=jnp.array([_POINT_RGB, _GOAL_RGB], jnp.float32),
            box_ids=jnp.array([SEG_POINT, SEG_GOAL], jnp.int32),
            plane_rgb=jnp.array(_TABLE_RGB, jnp.float32),
        )
        K = intrinsics_from_fovy(self.config.fovy, height, width).astype(jnp.float32)
        cam2world = _CAMERAS[view](pos).astype(jnp.float32)
        rgb, depth, seg = render_boxes(scene, K, cam2world, height, width)
        return {
            f"rgb/{view}": jnp.round(jnp.clip(rgb, 0, 1) * 255).astype(jnp.uint8),
            f"depth/{view}": depth.astype(jnp.float32),
            f"seg/{view}": seg.astype(jnp.int32),
            f"K/{view}": K,
            f"cam2world/{view}": cam2world,
        }


# ------------------------------------------------------------------------------- mjx_boxes

# Collision filter: boxes touch the floor and the pusher, not each other (a box-box pair costs
# compile time); the pusher, held up by its slide joints, touches only the boxes. Solver
# iterations are few: tests need speed, not accuracy.
BOXES_XML = """
<mujoco model="mjx_boxes">
  <option timestep="0.01" iterations="4" ls_iterations="8"/>
  <asset><material name="floor" rgba="0.55 0.45 0.35 1"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1" material="floor" contype="1" conaffinity="0"/>
    <body name="pusher" pos="-0.2 0 0.04">
      <joint name="pusher_x" type="slide" axis="1 0 0" damping="4" range="-0.5 0.5"/>
      <joint name="pusher_y" type="slide" axis="0 1 0" damping="4" range="-0.5 0.5"/>
      <geom type="sphere" size="0.03" mass="1" rgba="0.8 0.8 0.8 1" contype="2" conaffinity="0"/>
    </body>
    <body name="red" pos="0 0 0.04">
      <freejoint/>
      <geom type="box" size="0.04 0.04 0.04" mass="0.2" rgba="0.85 0.15 0.15 1"
            contype="0" conaffinity="3"/>
    </body>
    <body name="blue" pos="0 0.2 0.04">
      <freejoint/>
      <geom type="box" size="0.04 0.04 0.04" mass="0.2" rgba="0.15 0.3 0.85 1"
            contype="0" conaffinity="3"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="pusher_x" gear="4" ctrlrange="-1 1"/>
    <motor joint="pusher_y" gear="4" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
_PUSHER, _RED, _BLUE = slice(0, 2), slice(2, 9), slice(9, 16)  # qpos ranges


@dataclasses.dataclass(frozen=True)
class BoxPushConfig(MjxEnvConfig):
    """Push the red box to a goal on the floor."""

    n_substeps: int = 2  # 50 Hz control over 100 Hz physics
    success_radius: float = 0.05  # m, red box centre to goal, in the floor plane
    position_noise: float = 0.03  # m, uniform noise on every start position


class BoxPush(MjxEnv):
    """`mjx_boxes`: action f32 [2] (pusher motor forces, in [-1, 1]).

    obs: `proprio` f32 [4] (pusher x, y and their velocities), `boxes` f32 [2, 3] (red, blue
    centres), `goal` f32 [2]. metrics: `distance`, `success` (and `diverged`).
    """

    def __init__(self, config: BoxPushConfig = BoxPushConfig()):
        super().__init__(mujoco.MjModel.from_xml_string(BOXES_XML), config)

    def reset_data(self, rng: jax.Array) -> mjx.Data:
        noise = self.config.position_noise
        xy = jax.random.uniform(rng, (3, 2), jnp.float32, -noise, noise)
        qpos = jnp.asarray(self.model.qpos0, jnp.float32)
        qpos = qpos.at[_PUSHER].add(xy[0]).at[2:4].add(xy[1]).at[9:11].add(xy[2])
        return self.make_data(qpos=qpos)

    def reset_info(self, rng: jax.Array, data: mjx.Data) -> dict:
        del data
        goal = jnp.array([0.2, 0.0]) + jax.random.uniform(rng, (2,), jnp.float32, -0.05, 0.05)
        return {"goal": goal}

    def observe(self, data: mjx.Data, info: dict) -> Obs:
        pusher = jnp.concatenate([data.qpos[_PUSHER], data.qvel[_PUSHER]])
        boxes = jnp.stack([data.qpos[_RED][:3], data.qpos[_BLUE][:3]])
        return {"proprio": pusher, "boxes": boxes, "goal": info["goal"]}

    def metrics(self, data: mjx.Data, info: dict) -> dict:
        distance = jnp.linalg.norm(data.qpos[_RED][:2] - info["goal"])
        return {"distance": distance, "success": distance < self.config.success_radius}


register("point_reach", PointReach, PointReachConfig())
register("point_reach_pixels", PointReach, PointReachConfig(views=("front", "wrist")))
register("mjx_boxes", BoxPush, BoxPushConfig())
