"""Scripted experts for the RLBench-like tasks: keyframe plans run by `envs_mjx.experts`'
`WaypointExpert` (one `lax.switch` over the task id, so one program serves all three tasks).

    env = envs_mjx.make("rlbench/pick_up_cup", views=())
    expert = rlbench_expert(env)
    es = expert.init(state)
    action, es = expert.act(state, es)                 # f32 [7], jit- and vmap-able
    final, out = experts.rollout(env, expert, batched_state, 300)

Keyframes, each reached by IK with the commanded pose moving at a capped speed (RLBench's
keyframe actions executed by a planner, here by interpolation):

* knife: above the handle, down, grip near the centre of mass, lift, carry over the board while
  turning the knife to the board's long axis, lower to 5 mm above it, release, retreat.
* umbrella: above the handle, down to it with the fingers closing across the plane of its lean
  (both pads lie along the tilted handle), grip, lift 28 cm straight up (the canopy slides off the
  rims it leans on), hold.
* cup: above the target cup's wall that faces away from the distractor, down (one pad inside the
  cup, one outside), grip the wall, lift 20 cm, hold.

Grasp yaws are chosen modulo the gripper's (and object's) symmetry to keep the wrist joint near
the middle of its range (`comfortable_yaw`). The knife's and cup's grasp keyframes are read from
the start snapshot, the knife's carry from where the knife sits in the hand now (so a grip that
slipped is still placed centred), the umbrella's from where it is now: its tip creeps under
MuJoCo's soft friction, its lean growing by about 1 deg/s (see `envs_mjx.tasks.rlbench`).
"""

import jax
import jax.numpy as jnp

from envs_mjx.control import ee_action
from envs_mjx.experts import (
    CLOSED,
    NEVER,
    OPEN,
    ExpertConfig,
    Plan,
    WaypointExpert,
    make_plan,
    waypoint,
)
from envs_mjx.tasks import rlbench as rb
from envs_mjx.tasks.base import quat_to_mat

_FOREVER = 10**6  # max_steps of the final keyframe: hold until the episode ends
_CLOSE_STEPS = 12  # steps for the fingers to close on an object
_OPEN_STEPS = 10
CARRY_Z = 0.10  # ee height while carrying the knife
KNIFE_GRASP_Z = 0.013  # ee above the knife's base when gripping (pad tips 5 mm above the table)
KNIFE_RELEASE_GAP = 0.005  # m between the knife and the board when the fingers open
CUP_GRASP_Z = 0.055  # ee above the cup's base: the pads span 4.7 .. 9.1 cm, the rim is at 8 cm
CUP_GRASP_OUT = 0.003  # m the grasp point sits outward of the wall's mid-plane (pad clearance)
CUP_LIFT_Z = 0.2  # ee height the cup is lifted to
UMBRELLA_LIFT = 0.28  # m the umbrella is raised (its stand is 15 cm tall)
APPROACH = 0.08  # m above a grasp point before descending


def _yaw(rot: jax.Array) -> jax.Array:
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def comfortable_yaw(theta: jax.Array, period: float, at: jax.Array) -> jax.Array:
    """The gripper yaw congruent to `theta` modulo `period` that keeps the wrist (joint 7)
    nearest the middle of its range for a top-down grasp at `at` [3]: that yaw is the arm's
    azimuth plus pi / 4 (the hand's mount), and joint 7 has +-2.9 rad, so a yaw more than ~2 rad
    from it cannot be reached (or turned further while carrying)."""
    centre = jnp.arctan2(at[1], at[0]) + jnp.pi / 4
    return centre + (theta - centre + period / 2) % period - period / 2


def _start_frame(env: "rb.RLBenchEnv", info: dict, name: str):
    """World position [3] and rotation [3, 3] of free object `name` at the task's start."""
    body = env.scene.object_bodies[name]
    start = info["start"]
    return start["xpos"][body], quat_to_mat(start["xquat"][body])


def _xyz(xy: jax.Array, z: jax.Array | float) -> jax.Array:
    return jnp.stack([xy[0], xy[1], jnp.asarray(z, jnp.float32)])


def knife_plan(env: "rb.RLBenchEnv", data, info) -> Plan:
    pos0, rot0 = _start_frame(env, info, "knife")
    grasp = pos0 + rot0 @ jnp.array([rb.KNIFE_GRASP_X, 0.0, 0.0])
    grip_yaw = comfortable_yaw(_yaw(rot0), jnp.pi, grasp)
    # The carry, from where the knife is in the hand now: turn it by `turn` about the ee so that
    # its axis lies along the board's (either way round), its midpoint over the board's centre.
    pos, rot = env._frame(data, "knife")
    ee = ee_action(env.scene, data)
    board, board_rot = env._frame(data, "chopping_board")
    turn = rb.wrap_half(_yaw(board_rot) - _yaw(rot))
    mid = pos + rot @ jnp.array([rb.KNIFE_AXIS[1], 0.0, 0.0])
    c, s = jnp.cos(turn), jnp.sin(turn)
    place = board[:2] - jnp.array([[c, -s], [s, c]]) @ (mid - ee[:3])[:2]
    down = 2 * rb.BOARD_HALF[2] + (ee[2] - pos[2]) + KNIFE_RELEASE_GAP
    return make_plan([
        waypoint(_xyz(grasp, CARRY_Z), grip_yaw, OPEN, 0.015, 0, 90),
        waypoint(_xyz(grasp, pos0[2] + KNIFE_GRASP_Z), grip_yaw, OPEN, 0.004, 0, 60),
        waypoint(_xyz(grasp, pos0[2] + KNIFE_GRASP_Z), grip_yaw, CLOSED, NEVER, 0, _CLOSE_STEPS),
        waypoint(_xyz(grasp, CARRY_Z), grip_yaw, CLOSED, 0.015, 0, 60),
        waypoint(_xyz(place, CARRY_Z), ee[5] + turn, CLOSED, 0.006, 0, 120),
        waypoint(_xyz(place, down), ee[5] + turn, CLOSED, 0.004, 0, 60),
        waypoint(ee[:3], ee[5], OPEN, NEVER, 0, _OPEN_STEPS),
        waypoint(_xyz(ee[:2], 0.2), ee[5], OPEN, NEVER, 0, _FOREVER),
    ])  # fmt: skip


def umbrella_plan(env: "rb.RLBenchEnv", data, info) -> Plan:
    # The handle as it is now: the leaning umbrella creeps (its tip slides a few mm per second
    # under MuJoCo's soft friction), so the grasp follows it rather than its start pose.
    pos, rot = env._frame(data, "umbrella")
    handle = pos + rb.UMBRELLA_GRASP_Z * rot[:, 2]
    pos0, rot0 = _start_frame(env, info, "umbrella")
    lean = jnp.arctan2(rot0[1, 2], rot0[0, 2])  # heading of the start lean, fixed per episode
    yaw = comfortable_yaw(lean, jnp.pi, handle)  # fingers close normal to the lean
    lifted = jnp.append(handle[:2], pos0[2] + rb.UMBRELLA_GRASP_Z * rot0[2, 2] + UMBRELLA_LIFT)
    return make_plan([
        waypoint(handle + jnp.array([0.0, 0.0, APPROACH]), yaw, OPEN, 0.01, 0, 90),
        waypoint(handle, yaw, OPEN, 0.004, 0, 60),
        waypoint(handle, yaw, CLOSED, NEVER, 0, _CLOSE_STEPS),
        waypoint(lifted, yaw, CLOSED, NEVER, 0, _FOREVER),
    ])  # fmt: skip


def cup_plan(env: "rb.RLBenchEnv", data, info) -> Plan:
    del data
    pos, rot = _start_frame(env, info, "target_cup")
    other, _ = _start_frame(env, info, "distractor_cup")
    # The fingers close across a wall: any of the 4 yaws of the square cup, modulo the half turn.
    yaw = comfortable_yaw(_yaw(rot), jnp.pi / 2, pos)
    normal = jnp.stack([-jnp.sin(yaw), jnp.cos(yaw), 0.0 * yaw])  # the closing axis
    offset = rb.CUP_WALL_OFFSET + CUP_GRASP_OUT
    walls = jnp.stack([pos + offset * normal, pos - offset * normal])  # the two walls across it
    wall = walls[jnp.argmax(jnp.linalg.norm(walls[:, :2] - other[:2], axis=-1))]
    return make_plan([
        waypoint(_xyz(wall, pos[2] + 0.15), yaw, OPEN, 0.01, 0, 90),
        waypoint(_xyz(wall, pos[2] + CUP_GRASP_Z), yaw, OPEN, 0.004, 0, 60),
        waypoint(_xyz(wall, pos[2] + CUP_GRASP_Z), yaw, CLOSED, NEVER, 0, _CLOSE_STEPS),
        waypoint(_xyz(wall, CUP_LIFT_Z), yaw, CLOSED, NEVER, 0, _FOREVER),
    ])  # fmt: skip


def rlbench_plans(env: "rb.RLBenchEnv"):
    """One plan function `plan(data, info) -> Plan` per task, in the env's task order."""
    plans = {
        "put_knife_on_chopping_board": knife_plan,
        "take_umbrella_out_of_umbrella_stand": umbrella_plan,
        "pick_up_cup": cup_plan,
    }
    return [lambda d, i, p=plans[name]: p(env, d, i) for name in env.task_names]


def rlbench_expert(env: "rb.RLBenchEnv", config: ExpertConfig | None = None) -> WaypointExpert:
    """The scripted expert for every RLBench-like task (`config`: `ExpertConfig()` if None)."""
    return WaypointExpert(env, rlbench_plans(env), ExpertConfig() if config is None else config)
