"""Scripted experts: jit-able waypoint state machines that produce absolute 7-DoF actions.

A task's expert is a *plan*: up to `MAX_PHASES` waypoints (ee position, yaw of a top-down
gripper, gripper opening), computed from the object and fixture poses at the (sub)task start
(`info["start"]`). The commanded target moves toward the current waypoint at a capped speed; a
phase ends when the ee is within the waypoint's tolerance (after its minimum steps) or when its
step budget runs out. One `lax.switch` over `info["task_id"]` picks the plan, so one program
serves every task of a scene:

    expert = playtable_expert(env)
    es = expert.init(state)                    # after reset or set_task
    action, es = expert.act(state, es)         # action: f32 [7]; both jit and vmap
    final, out = rollout(env, expert, state, num_steps)   # lax.while_loop; out['success']

Other scenes write their own plan functions with `waypoint` / `make_plan` and reuse
`WaypointExpert` (plan function signature: `plan(data, info) -> Plan`).
"""

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from mujoco import mjx

from envs_mjx.control import ee_action
from envs_mjx.env import State
from envs_mjx.tasks import playtable as pt
from envs_mjx.tasks.base import SceneTaskEnv, quat_to_mat, wrap_angle

MAX_PHASES = 10  # waypoints per plan (shorter plans are padded)
DOWN = math.pi  # roll of a gripper pointing straight down (pitch 0)
OPEN, CLOSED = 1.0, 0.0
NEVER = -1.0  # a tolerance that is never met: the phase runs for its step budget


class Plan(NamedTuple):
    """One world's waypoints. pose: [P, 7] absolute actions; tol: [P] m; min_steps, max_steps:
    [P] int32; count: int32 [] phases in use; first: int32 [] the phase to start in."""

    pose: jax.Array
    tol: jax.Array
    min_steps: jax.Array
    max_steps: jax.Array
    count: jax.Array
    first: jax.Array


def waypoint(pos, yaw, grip, tol=0.01, min_steps=0, max_steps=60) -> dict:
    """One phase: move the ee to `pos` [3] pointing down with `yaw`, gripper opening `grip`."""
    pos = jnp.asarray(pos, jnp.float32)
    pose = jnp.concatenate(
        [
            pos,
            jnp.stack([jnp.float32(DOWN), jnp.float32(0.0), jnp.asarray(yaw, jnp.float32)]),
            jnp.asarray(grip, jnp.float32)[None],
        ]
    )
    return {"pose": pose, "tol": tol, "min_steps": min_steps, "max_steps": max_steps}


def make_plan(phases: Sequence[dict], first=0) -> Plan:
    """Stack waypoints into a `Plan` padded to MAX_PHASES."""
    if not 0 < len(phases) <= MAX_PHASES:
        raise ValueError(f"a plan needs 1..{MAX_PHASES} phases, got {len(phases)}")
    pad = list(phases) + [phases[-1]] * (MAX_PHASES - len(phases))
    return Plan(
        pose=jnp.stack([p["pose"] for p in pad]),
        tol=jnp.asarray([p["tol"] for p in pad], jnp.float32),
        min_steps=jnp.asarray([p["min_steps"] for p in pad], jnp.int32),
        max_steps=jnp.asarray([p["max_steps"] for p in pad], jnp.int32),
        count=jnp.int32(len(phases)),
        first=jnp.asarray(first, jnp.int32),
    )


@struct.dataclass
class ExpertState:
    phase: jax.Array  # int32 [] current phase of the plan
    phase_steps: jax.Array  # int32 [] steps spent in it
    command: jax.Array  # f32 [7] the last action sent


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    max_speed: float = 0.3  # m/s the commanded position moves at
    max_turn: float = 2.0  # rad/s the commanded yaw turns at
    yaw_tol: float = 0.08  # rad: a waypoint is reached only with the yaw this close


class WaypointExpert:
    """Runs `plans[task_id](data, info)` as a state machine (see the module docstring)."""

    def __init__(
        self,
        env: SceneTaskEnv,
        plans: Sequence[Callable[[mjx.Data, dict], Plan]],
        config: ExpertConfig = ExpertConfig(),
    ):
        if len(plans) != env.num_tasks:
            raise ValueError(f"need one plan per task ({env.num_tasks}), got {len(plans)}")
        self.env, self.plans, self.config = env, tuple(plans), config

    def plan(self, state: State) -> Plan:
        data, info = state.data, state.info
        return jax.lax.switch(info["task_id"], [lambda p=p: p(data, info) for p in self.plans])

    def init(self, state: State) -> ExpertState:
        """The expert's state at a (sub)task start (after `reset` or `set_task`)."""
        command = ee_action(self.env.scene, state.data)
        return ExpertState(self.plan(state).first, jnp.zeros((), jnp.int32), command)

    def act(self, state: State, es: ExpertState) -> tuple[jax.Array, ExpertState]:
        """The next absolute action [7] and the updated expert state."""
        cfg, dt = self.config, self.env.dt
        plan = self.plan(state)
        ee = ee_action(self.env.scene, state.data)
        target = plan.pose[es.phase]
        err = jnp.linalg.norm(ee[:3] - target[:3])
        yaw_err = jnp.abs(wrap_angle(ee[5] - target[5]))
        reached = (err < plan.tol[es.phase]) & (yaw_err < cfg.yaw_tol)
        steps = es.phase_steps
        advance = (steps >= plan.min_steps[es.phase]) & (
            reached | (steps >= plan.max_steps[es.phase])
        )
        phase = jnp.where(advance, jnp.minimum(es.phase + 1, plan.count - 1), es.phase)
        steps = jnp.where(advance, 0, steps + 1)
        target = plan.pose[phase]
        # The commanded pose approaches the waypoint at capped speeds.
        delta = target[:3] - es.command[:3]
        dist = jnp.linalg.norm(delta)
        pos = es.command[:3] + delta * jnp.minimum(1.0, cfg.max_speed * dt / (dist + 1e-9))
        turn = wrap_angle(target[5] - es.command[5])
        yaw = es.command[5] + jnp.clip(turn, -cfg.max_turn * dt, cfg.max_turn * dt)
        action = jnp.concatenate([pos, target[3:5], yaw[None], target[6:]])
        return action, ExpertState(phase.astype(jnp.int32), steps.astype(jnp.int32), action)


def rollout(
    env: SceneTaskEnv,
    expert: WaypointExpert,
    state: State,
    num_steps: jax.Array | int,
    render: bool = False,
) -> tuple[State, dict[str, jax.Array]]:
    """Run the expert for up to `num_steps` (may be traced) steps on a batch of worlds
    (`state` with a leading axis); each world stops at its first success or divergence.

    Returns the final states and per world: `success` bool [B], `steps` int32 [B] (the step of
    the first success, -1 where none) and `diverged` bool [B]. One `lax.while_loop`: the same
    program for every horizon.
    """
    step = jax.vmap(lambda s, a: env.step(s, a, render=render))
    act = jax.vmap(expert.act)
    es = jax.vmap(expert.init)(state)
    batch = state.done.shape

    def body(carry):
        i, state, es, success, diverged, first = carry
        action, es = act(state, es)
        new = step(state, action)
        stop = success | diverged
        new = jax.tree.map(  # finished worlds hold still
            lambda a, b: jnp.where(stop.reshape(stop.shape + (1,) * (a.ndim - 1)), b, a),
            new,
            state,
        )
        hit = (new.metrics["success"] > 0) & ~stop
        first = jnp.where(hit, i + 1, first)
        diverged = diverged | ((new.metrics["diverged"] > 0) & ~stop)
        return i + 1, new, es, success | hit, diverged, first

    def cond(carry):
        i, _, _, success, diverged, _ = carry
        return (i < num_steps) & ~jnp.all(success | diverged)

    success = state.metrics["success"] > 0
    init = (
        jnp.int32(0),
        state,
        es,
        success,
        jnp.zeros(batch, bool),
        jnp.where(success, 0, -1).astype(jnp.int32),
    )
    _, state, _, success, diverged, first = jax.lax.while_loop(cond, body, init)
    return state, {"success": success, "steps": first, "diverged": diverged}


# ------------------------------------------------------------------------------ playtable

_LIFT_CENTRE = 0.2  # rad: the middle of the yaws the arm reaches well pointing down
_APPROACH = 0.08  # m above an object's top before descending
_CARRY_Z = 0.15  # m: ee height while carrying a block
_CLOSE_STEPS = 12  # steps for the fingers to close on an object
_OPEN_STEPS = 8


def _block_yaw(quat: jax.Array) -> jax.Array:
    rot = quat_to_mat(quat)
    return jnp.arctan2(rot[1, 0], rot[0, 0])


def _grasp_yaw(theta: jax.Array, period: jax.Array, centre: float | jax.Array) -> jax.Array:
    """The yaw congruent to `theta` modulo `period` nearest `centre`: the gripper then closes
    across the block's y axis (or its x axis, for square blocks with period pi / 2)."""
    return centre + (theta - centre + period / 2) % period - period / 2


def playtable_plans(env: "pt.PlaytableEnv") -> list[Callable[[mjx.Data, dict], Plan]]:
    """One plan function per playtable task, in task order."""
    half = jnp.asarray(env.block_half)  # [3, 3]
    period = jnp.where(
        jnp.asarray(np.abs(env.block_half[:, 0] - env.block_half[:, 1]) < 1e-3), jnp.pi / 2, jnp.pi
    )  # square footprints grasp every quarter turn
    bodies = env.block_body
    handle0, slider0 = jnp.asarray(env.drawer_handle0), jnp.asarray(env.slider_handle0)
    button, hinge = jnp.asarray(env.button_top0), jnp.asarray(env.switch_hinge)
    adr = env.fixture_adr

    def plan_from(info, phases, first=-1):
        """`phases` after a preamble that lets go of whatever the hand holds and rises clear
        (a chain's previous subtask may end with the fingers closed low in the scene). `first`
        >= 0 skips the preamble and starts at that phase of `phases`."""
        ee0 = info["start"]["ee"]
        held = ee0[6] < 0.9
        preamble = [
            waypoint(ee0[:3], ee0[5], OPEN, NEVER, 0, jnp.where(held, _OPEN_STEPS, 0)),
            waypoint(
                jnp.stack([ee0[0], ee0[1], jnp.maximum(ee0[2], 0.12)]), ee0[5], OPEN, 0.02, 0, 40
            ),
        ]
        first = jnp.asarray(first)
        return make_plan([*preamble, *phases], jnp.where(first >= 0, first + 2, 0))

    def block(info, i):
        """Start centre [3], yaw, half extents [3], grasp-height ee z of block i (traced ok)."""
        start = info["start"]
        pos = start["xpos"][jnp.asarray(bodies)[i]]
        yaw = _block_yaw(start["xquat"][jnp.asarray(bodies)[i]])
        h = half[i]
        grasp_z = jnp.maximum(pos[2] - h[2] + 0.012, pos[2] - 0.01)
        return pos, yaw, h, grasp_z

    def pick(pos, g, h, grasp_z, lift_to):
        return [
            waypoint(jnp.stack([pos[0], pos[1], pos[2] + h[2] + _APPROACH]), g, OPEN, 0.015, 0, 90),
            waypoint(jnp.stack([pos[0], pos[1], grasp_z]), g, OPEN, 0.005, 0, 60),
            waypoint(jnp.stack([pos[0], pos[1], grasp_z]), g, CLOSED, NEVER, 0, _CLOSE_STEPS),
            waypoint(jnp.stack([pos[0], pos[1], lift_to]), g, CLOSED, 0.01, 0, 60),
        ]

    def lift(i):
        def plan(data, info):
            pos, yaw, h, gz = block(info, i)
            g = _grasp_yaw(yaw, period[i], _LIFT_CENTRE)
            phases = pick(pos, g, h, gz, pos[2] + 0.12)
            return plan_from(info, [*phases, {**phases[-1], "tol": NEVER, "max_steps": 10**6}])

        return plan

    def push(i, side):
        # Two-point push: fingers across the push direction (yaw pi / 2), 3 cm apart, so a block
        # met corner first turns flush against both pads instead of spinning away.
        yaw, spread = math.pi / 2, 0.375

        def plan(data, info):
            pos, theta, h, _ = block(info, i)
            ext = jnp.abs(jnp.sin(theta)) * h[0] + jnp.abs(jnp.cos(theta)) * h[1]
            back = pos[1] - side * (ext + 0.01 + 0.025)
            end = pos[1] - side * (ext + 0.01) + side * 0.16
            z = 0.012
            at = lambda y, z: jnp.stack([pos[0], y, z])  # noqa: E731
            return plan_from(
                info,
                [
                    waypoint(at(back, 0.1), yaw, spread, 0.015, 0, 90),
                    waypoint(at(back, z), yaw, spread, 0.005, 0, 60),
                    waypoint(at(end, z), yaw, spread, 0.008, 0, 90),
                    waypoint(at(end, 0.1), yaw, spread, NEVER, 0, 10**6),
                ],
            )

        return plan

    def rotate(i, side):
        turn = side * math.radians(75)  # past the 60 deg threshold, within the wrist range

        def plan(data, info):
            pos, yaw, h, gz = block(info, i)
            g0 = _grasp_yaw(yaw, period[i], _LIFT_CENTRE - turn / 2)
            g1 = g0 + turn
            up = gz + 0.015
            at = lambda z: jnp.stack([pos[0], pos[1], z])  # noqa: E731
            return plan_from(
                info,
                [
                    *pick(pos, g0, h, gz, up),
                    waypoint(at(up), g1, CLOSED, 0.01, 0, 60),
                    waypoint(at(gz + 0.002), g1, CLOSED, 0.005, 0, 30),
                    waypoint(at(gz + 0.002), g1, OPEN, NEVER, 0, _OPEN_STEPS),
                    waypoint(at(pos[2] + h[2] + _APPROACH), g1, OPEN, NEVER, 0, 10**6),
                ],
            )

        return plan

    def drawer(target_q):
        def plan(data, info):
            q0 = info["start"]["qpos"][adr["drawer"]]
            x, y, z = handle0[0] - q0, handle0[1], handle0[2] - 0.004
            end = handle0[0] - target_q
            yaw = math.pi / 2  # fingers close along x, around the handle bar (along y)
            return plan_from(
                info,
                [
                    waypoint(jnp.stack([x, y, 0.15]), yaw, OPEN, 0.015, 0, 90),
                    waypoint(jnp.stack([x, y, z]), yaw, OPEN, 0.005, 0, 60),
                    waypoint(jnp.stack([x, y, z]), yaw, CLOSED, NEVER, 0, _CLOSE_STEPS),
                    waypoint(jnp.stack([end, y, z]), yaw, CLOSED, 0.01, 0, 90),
                    waypoint(jnp.stack([end, y, z]), yaw, OPEN, NEVER, 0, _OPEN_STEPS),
                    waypoint(jnp.stack([end, y, 0.15]), yaw, OPEN, NEVER, 0, 10**6),
                ],
            )

        return plan

    def slider(target_y):
        def plan(data, info):
            q0 = info["start"]["qpos"][adr["slider"]]
            x, y, z = slider0[0], slider0[1] + q0, slider0[2] - 0.005
            wide = 0.6  # fingers 2.4 cm apart around the 0.9 cm handle, clear of the blocks
            return plan_from(
                info,
                [
                    waypoint(jnp.stack([x, y, 0.17]), 0.0, wide, 0.015, 0, 90),
                    waypoint(jnp.stack([x, y, z]), 0.0, wide, 0.005, 0, 60),
                    waypoint(jnp.stack([x, y, z]), 0.0, CLOSED, NEVER, 0, _CLOSE_STEPS),
                    waypoint(jnp.stack([x, target_y, z]), 0.0, CLOSED, 0.01, 0, 90),
                    waypoint(jnp.stack([x, target_y, z]), 0.0, wide, NEVER, 0, _OPEN_STEPS),
                    waypoint(jnp.stack([x, target_y, 0.17]), 0.0, wide, NEVER, 0, 10**6),
                ],
            )

        return plan

    def press(data, info):
        x, y, top = button[0], button[1], button[2]
        return plan_from(
            info,
            [
                waypoint(jnp.stack([x, y, top + 0.07]), 0.0, CLOSED, 0.01, 0, 90),
                waypoint(jnp.stack([x, y, top - 0.01]), 0.0, CLOSED, NEVER, 0, 12),
                waypoint(jnp.stack([x, y, top + 0.07]), 0.0, CLOSED, NEVER, 0, 10**6),
            ],
        )

    def switch(side):
        # Push the lever's upper part with the closed pads from the -x side (on) or +x (off).
        def plan(data, info):
            x0, y, z = hinge[0] - side * 0.07, hinge[1], 0.085
            end = hinge[0] - side * 0.005  # the lever then stands ~0.37 rad past upright
            return plan_from(
                info,
                [
                    waypoint(jnp.stack([x0, y, 0.2]), 0.0, CLOSED, 0.015, 0, 90),
                    waypoint(jnp.stack([x0, y, z]), 0.0, CLOSED, 0.006, 0, 60),
                    waypoint(jnp.stack([end, y, z]), 0.0, CLOSED, 0.006, 0, 60),
                    waypoint(jnp.stack([x0 + side * 0.02, y, z]), 0.0, CLOSED, 0.01, 0, 30),
                    waypoint(jnp.stack([x0 + side * 0.02, y, 0.2]), 0.0, CLOSED, NEVER, 0, 10**6),
                ],
            )

        return plan

    def others_xy(info, i):
        """[3, 2] start xy of the blocks, with block i moved far away (excluded)."""
        xy = info["start"]["xpos"][jnp.asarray(bodies), :2]
        return jnp.where((jnp.arange(len(bodies)) == i)[:, None], 1e3, xy)

    def free_spot(candidates, others):
        gap = jnp.min(jnp.linalg.norm(candidates[:, None] - others[None], axis=-1), axis=1)
        return candidates[jnp.argmax(gap)]

    def carry(i, dest_xy, surface_z, data, info):
        """Pick block i (unless grasped at the start), carry it over dest_xy, set it down with
        its bottom 4 mm above surface_z, release, retreat."""
        pos, yaw, h, gz = block(info, i)
        held = jnp.stack([info["start"]["sym"][b] for b in pt.BLOCKS])[i] == pt.GRASPED
        ee0 = info["start"]["ee"]
        g = jnp.where(held, ee0[5], _grasp_yaw(yaw, period[i], _LIFT_CENTRE))
        offset = jnp.where(held, ee0[2] - pos[2], gz - pos[2])  # ee above the block centre
        down = surface_z + h[2] + 0.004 + offset
        at = lambda xy, z: jnp.stack([xy[0], xy[1], z])  # noqa: E731
        return plan_from(
            info,
            [
                *pick(pos, g, h, gz, _CARRY_Z),
                waypoint(at(dest_xy, _CARRY_Z), g, CLOSED, 0.015, 0, 90),
                waypoint(at(dest_xy, down), g, CLOSED, 0.006, 0, 60),
                waypoint(at(dest_xy, down), g, OPEN, NEVER, 0, _OPEN_STEPS),
                waypoint(at(dest_xy, _CARRY_Z), g, OPEN, NEVER, 0, 10**6),
            ],
            first=jnp.where(held, 4, -1),
        )

    def place_slider(data, info):
        i = jnp.maximum(pt.carried_block(info["start"]["sym"]), 0)
        dest = free_spot(jnp.asarray(pt.SLIDER_SLOTS), others_xy(info, i))
        return carry(i, dest, 0.0, data, info)

    def place_drawer(data, info):
        i = jnp.maximum(pt.carried_block(info["start"]["sym"]), 0)
        q0 = info["start"]["qpos"][adr["drawer"]]
        centre = jnp.stack(
            [env.drawer_body0[0] - q0 + pt.DRAWER_BLOCK_OFFSET, jnp.float32(env.drawer_body0[1])]
        )
        candidates = centre + jnp.array([[0.0, 0.0], [-0.06, 0.0], [0.06, 0.0]])
        dest = free_spot(candidates, others_xy(info, i))
        return carry(i, dest, env.drawer_floor_z, data, info)

    def stack(data, info):
        sym = info["start"]["sym"]
        i, j = jnp.maximum(pt.carried_block(sym), 0), jnp.maximum(pt.base_block(sym), 0)
        base = info["start"]["xpos"][jnp.asarray(bodies)[j]]
        return carry(i, base[:2], base[2] + half[j, 2], data, info)

    def unstack(data, info):
        locs = jnp.stack([info["start"]["sym"][b] for b in pt.BLOCKS])
        i = jnp.argmax(locs == pt.STACKED)
        dest = free_spot(jnp.asarray(pt.TABLE_SLOTS), others_xy(info, i))
        return carry(i, dest, 0.0, data, info)

    plans = {
        "open_drawer": drawer(0.195),
        "close_drawer": drawer(0.0),
        "move_slider_left": slider(0.135),
        "move_slider_right": slider(-0.135),
        "turn_on_lightbulb": switch(+1),
        "turn_off_lightbulb": switch(-1),
        "turn_on_led": press,
        "turn_off_led": press,
        "place_in_slider": place_slider,
        "place_in_drawer": place_drawer,
        "stack_block": stack,
        "unstack_block": unstack,
    }
    for i, colour in enumerate(pt.COLOURS):
        for where in ("table", "slider", "drawer"):
            plans[f"lift_{colour}_block_{where}"] = lift(i)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            plans[f"push_{colour}_block_{side}"] = push(i, sign)
            plans[f"rotate_{colour}_block_{side}"] = rotate(i, sign)
    return [plans[name] for name in env.task_names]


def playtable_expert(env: "pt.PlaytableEnv", config: ExpertConfig = ExpertConfig()):
    """The scripted expert for every playtable task."""
    return WaypointExpert(env, playtable_plans(env), config)
