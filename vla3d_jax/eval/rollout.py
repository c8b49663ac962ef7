"""The batched closed-loop rollout engine: a policy interface and one jitted program that runs a
batch of episodes, or of chains of subtasks, to the end.

    policy = baselines.expert_policy(expert)            # any `Policy`
    engine = Engine(env, policy, RolloutConfig(max_steps=360), texts, switch=env.set_task)
    state = jax.jit(jax.vmap(env.reset_task))(reset_keys, first_tasks)   # [B] worlds
    out = engine.run(params, state, tasks, policy_keys, record)         # state is donated
    out["success"]                                      # bool [B, S]: subtask s of world b

A policy (`Policy`) is a pair of pure batched functions over B worlds:

    init(params, inp, rng) -> policy_state
    act(params, policy_state, inp, rng) -> (actions f32 [B, K, 7], policy_state)

`inp` is a `PolicyInput` (the env's observations, each world's instruction token ids, flags);
`rng` holds one key per world ([B]), so a world's trajectory never depends on which other worlds
share its batch. Actions are absolute end-effector targets (xyz, extrinsic XYZ Euler angles,
gripper opening in [0, 1]). The engine calls `act` when a world's K actions are used up (and at
the start of each episode or subtask); the other worlds keep their plans, whatever `act` returned
for them is discarded. Two execution modes:

* `dense`: the K actions are sent one per control step: a re-plan every K steps.
* `keyframe`: the K actions are keyframes. The commanded pose moves toward the current keyframe
  at capped linear and angular speeds (as the scripted experts do; the env's IK tracks it), the
  gripper command jumps; a keyframe is done when the command has arrived, the ee (the first 7
  entries of `obs["proprio"]`) is within tolerance and the fingers have had `gripper_steps` since
  the gripper command changed, or after `max_steps`. After the K-th, the policy re-plans.

The program is one `lax.while_loop` over control steps with the vmapped env. A world stops at
success of its last subtask, at divergence, or when a subtask's step budget (or policy-call
budget) runs out, and then holds still. With `switch` (the env's `set_task`), a success starts
the world's next subtask without a reset, under `lax.cond` so that steps without a switch pay
nothing. Images are rendered only on steps after which some world will call the policy (or a
frame is recorded), by a separate batched renderer (`batch_renderer`); envs without one render
inside every step when the policy needs images. `run_chunked` runs any number of episodes through
one compiled program, chunk by chunk, the last chunk padded.
"""

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh

from envs_mjx import camera as camlib
from envs_mjx.control import euler_to_mat, rotation_error
from envs_mjx.env import Env, MjxEnv, Obs, State, split_keys, tree_where
from envs_mjx.tasks.base import SceneTaskEnv
from envs_mjx.trivial import PointReach
from vla3d_jax import sharding

MODES = ("dense", "keyframe")
ACTION_SIZE = 7  # xyz (m), extrinsic XYZ Euler angles (rad), gripper opening in [0, 1]


# ------------------------------------------------------------------------------- the policy


@struct.dataclass
class PolicyInput:
    """What a policy sees at a call, for B worlds."""

    obs: Obs  # the env's observations [B, ...]; images are fresh for every world that re-plans
    instruction: jax.Array  # int32 [B, L] token ids of each world's current instruction, 0-padded
    instruction_index: jax.Array  # int32 [B] its row in the instruction table
    new_task: jax.Array  # bool [B] first call of an episode or subtask: reset per-world memory
    acting: jax.Array  # bool [B] the worlds whose actions this call are used (the others wait)
    task_steps: jax.Array  # int32 [B] control steps since the (sub)task started
    state: Any = None  # the env `State` [B]: only for privileged policies (scripted experts)


def byte_tokens(texts: Sequence[str]) -> np.ndarray:
    """The default instruction encoding: UTF-8 bytes + 1, 0-padded. int32 [N, max length]."""
    encoded = [list(t.encode("utf-8")) for t in texts]
    out = np.zeros((len(texts), max([1, *map(len, encoded)])), np.int32)
    for i, ids in enumerate(encoded):
        out[i, : len(ids)] = np.asarray(ids, np.int32) + 1
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Policy:
    """A batched policy (see the module docstring). Both functions must be pure and jit-able."""

    init: Callable[[Any, PolicyInput, jax.Array], Any]  # (params, inp, keys [B]) -> state
    act: Callable[[Any, Any, PolicyInput, jax.Array], tuple[jax.Array, Any]]
    horizon: int = 1  # K: actions per call
    mode: str = "dense"  # "dense" (one action per step) or "keyframe" (interpolated keyframes)
    images: bool = True  # needs fresh images at each call (False: proprio / state only)
    privileged: bool = False  # reads the env state (`PolicyInput.state`): scripted experts only
    tokenize: Callable[[Sequence[str]], np.ndarray] = byte_tokens  # texts -> int32 [N, L] ids
    name: str = "policy"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(
                f"Policy {self.name!r}: mode must be one of {MODES}, got {self.mode!r}"
            )
        if self.horizon < 1:
            raise ValueError(f"Policy {self.name!r}: horizon must be >= 1, got {self.horizon}")


# ------------------------------------------------------------------------------- the config


@dataclasses.dataclass(frozen=True)
class KeyframeConfig:
    """How keyframes are executed (the experts' defaults: 0.3 m/s, 2 rad/s)."""

    max_speed: float = 0.3  # m/s the commanded position moves at
    max_turn: float = 2.0  # rad/s each commanded angle turns at
    pos_tol: float = 0.01  # m: the ee must come this close to a keyframe
    rot_tol: float = 0.1  # rad: and its orientation this close
    gripper_steps: int = 12  # steps the fingers get after the gripper command changes
    max_steps: int = 90  # steps after which a keyframe counts as done regardless

    def __post_init__(self):
        if not (self.max_speed > 0 and self.max_turn > 0 and self.pos_tol > 0 and self.rot_tol > 0):
            raise ValueError(f"KeyframeConfig speeds and tolerances must be > 0, got {self}")
        if self.gripper_steps < 0 or self.max_steps < 1:
            raise ValueError(f"KeyframeConfig: need gripper_steps >= 0, max_steps >= 1: {self}")


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Budgets and recording of a rollout."""

    max_steps: int = 360  # control steps per episode, or per subtask of a chain
    max_calls: int = 0  # policy calls per (sub)task (a keyframe budget); 0 = no limit
    keyframe: KeyframeConfig = KeyframeConfig()
    record_every: int = 0  # a frame of `record_view` every this many steps (0 = no frames)
    record_view: str = "front"
    record_worlds: int = 4  # frames of the first this many worlds of a batch

    def __post_init__(self):
        if self.max_steps < 1 or self.max_calls < 0 or self.record_every < 0:
            raise ValueError(
                f"RolloutConfig: need max_steps >= 1, max_calls >= 0, record_every >= 0: {self}"
            )
        if self.record_worlds < 1:
            raise ValueError(f"RolloutConfig.record_worlds must be >= 1, got {self.record_worlds}")


# ------------------------------------------------------------------------- env adapters


def batch_renderer(env: Env) -> Callable[[State], Obs] | None:
    """Images of a batch of states without stepping them (the keys `step(render=True)` would
    refresh), or None when `env` has no renderer apart from its step."""
    base = env.unwrapped
    if isinstance(base, SceneTaskEnv):
        if base.camera is None:
            return lambda state: {}
        views = base.config.views

        def render_scene(state: State) -> Obs:
            rgba = jax.vmap(base.geom_rgba)(state.data, state.info)
            jitter = state.info.get("camera_jitter")
            images = camlib.render_batch(base.camera, base.model, state.data, rgba, jitter)
            return {f"{k}/{v}": x[:, i] for k, x in images.items() for i, v in enumerate(views)}

        return render_scene
    if isinstance(base, MjxEnv):
        return lambda state: jax.vmap(base.render)(state.data, state.info)
    if isinstance(base, PointReach):
        if not base.config.views:
            return lambda state: {}
        # Its observation function renders; it is pure and cheap to call on its own.
        return lambda state: jax.vmap(lambda d, i: base._observe(d, i, True))(
            state.data, state.info
        )
    return None


@functools.cache
def batched_reset_task(env: Env) -> Callable[[jax.Array, jax.Array], State]:
    """`jit(vmap(env.reset_task))`, one per env object, so that every evaluator of that env in a
    process shares its compiled resets. (keys [B], task ids [B]) -> batched states. It runs once
    per batch of episodes, so on CPU it compiles quickly (`sharding.quick_compile_options`)."""
    return jax.jit(jax.vmap(env.reset_task), compiler_options=sharding.quick_compile_options())


def default_instruction_index(state: State) -> jax.Array:
    """int32 []: a world's row in the instruction table: its task id (0 without tasks)."""
    return jnp.asarray(state.info.get("task_id", 0), jnp.int32)


def default_ee_pose(state: State) -> jax.Array:
    """f32 [7]: a world's ee pose as an absolute action, the first 7 entries of its proprio."""
    return state.obs["proprio"][:ACTION_SIZE]


def _wrap(angle: jax.Array) -> jax.Array:
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _move(cmd: jax.Array, target: jax.Array, cfg: KeyframeConfig, dt: float):
    """The commanded poses [B, 7] one step closer to `target` [B, 7]; bool [B] arrived."""
    delta = target[:, :3] - cmd[:, :3]
    dist = jnp.linalg.norm(delta, axis=-1, keepdims=True)
    reach = cfg.max_speed * dt
    pos = jnp.where(dist <= reach, target[:, :3], cmd[:, :3] + delta * reach / (dist + 1e-12))
    turn = _wrap(target[:, 3:6] - cmd[:, 3:6])
    limit = cfg.max_turn * dt
    rot = jnp.where(
        jnp.abs(turn) <= limit, target[:, 3:6], cmd[:, 3:6] + jnp.clip(turn, -limit, limit)
    )
    arrived = (dist[:, 0] <= reach) & jnp.all(jnp.abs(turn) <= limit, axis=-1)
    return jnp.concatenate([pos, rot, target[:, 6:]], -1), arrived


# ------------------------------------------------------------------------------- the engine


class Engine:
    """A policy, an env and budgets compiled into one rollout program (`run`).

    `texts`: the instruction table (host strings), tokenised once by `policy.tokenize`;
    `instruction_index(state) -> int32 []` picks a world's row (default: its task id).
    `switch(state, task_id) -> state` (one world) starts a next subtask without a reset (the
    env's `set_task`); without it, tasks have one column. `renderer`: "auto" (`batch_renderer`)
    or a callable `(batched state) -> image obs`. `ee_pose(state) -> [7]` (one world) is the
    current pose the keyframe executor measures against. `mesh`: the worlds of each `run` are
    split over its devices (the batch must divide by its size) and the policy parameters
    replicated on it; None: wherever the inputs are (one device).
    """

    def __init__(
        self,
        env: Env,
        policy: Policy,
        config: RolloutConfig,
        texts: Sequence[str],
        *,
        instruction_index: Callable[[State], jax.Array] = default_instruction_index,
        switch: Callable[[State, jax.Array], State] | None = None,
        renderer: Any = "auto",
        ee_pose: Callable[[State], jax.Array] = default_ee_pose,
        mesh: Mesh | None = None,
    ):
        if env.action_size != ACTION_SIZE:
            raise ValueError(
                f"Engine: {type(env).__name__} takes actions of size {env.action_size}; the "
                f"engine sends absolute 7-DoF ee targets (size {ACTION_SIZE})"
            )
        self.env, self.policy, self.config = env, policy, config
        self.texts = tuple(texts)
        if not self.texts:
            raise ValueError("Engine: the instruction table `texts` is empty")
        tokens = np.asarray(policy.tokenize(self.texts))
        if tokens.ndim != 2 or tokens.shape[0] != len(self.texts):
            raise ValueError(
                f"policy {policy.name!r}: tokenize must return int ids [{len(self.texts)}, L], "
                f"got shape {tokens.shape}"
            )
        self.tokens = tokens.astype(np.int32)
        self.instruction_index = instruction_index
        self.switch = switch
        self.renderer = batch_renderer(env) if renderer == "auto" else renderer
        self.ee_pose = ee_pose
        self.dt = float(env.dt)
        self.mesh = mesh
        self._program = jax.jit(self._run, donate_argnums=(1,))

    @property
    def world_multiple(self) -> int:
        """What a batch of worlds must divide by: the mesh's device count (1 without one)."""
        return 1 if self.mesh is None else self.mesh.size

    def run(
        self, params: Any, state: State, tasks: jax.Array, keys: jax.Array, record: jax.Array
    ) -> dict[str, Any]:
        """The rollout program (see `_run`; `state` is donated), on the engine's mesh if any."""
        if self.mesh is not None:
            batch = state.done.shape[0]
            if batch % self.mesh.size:
                raise ValueError(
                    f"Engine: {batch} worlds do not split over the mesh's {self.mesh.size} "
                    "devices: make the batch (the evaluation's chunk) a multiple of it"
                )
            worlds = sharding.batch_sharding(self.mesh)
            state, tasks, keys = jax.device_put((state, tasks, keys), worlds)
            params = jax.device_put(params, sharding.replicated(self.mesh))
        return self._program(params, state, tasks, keys, record)

    def frames(self, num_subtasks: int) -> int:
        """Frames recorded per world for chains of `num_subtasks` (0 when not recording)."""
        every = self.config.record_every
        return 0 if every == 0 else num_subtasks * self.config.max_steps // every + 1

    def _inputs(self, state: State, new_task, acting, task_steps) -> PolicyInput:
        index = jax.vmap(self.instruction_index)(state)
        tokens = jnp.asarray(self.tokens)[jnp.clip(index, 0, len(self.texts) - 1)]
        return PolicyInput(
            obs=state.obs,
            instruction=tokens,
            instruction_index=index,
            new_task=new_task,
            acting=acting,
            task_steps=task_steps,
            state=state if self.policy.privileged else None,
        )

    def _check_actions(self, actions: jax.Array, batch: int) -> jax.Array:
        want = (batch, self.policy.horizon, ACTION_SIZE)
        if tuple(actions.shape) != want:
            raise ValueError(
                f"policy {self.policy.name!r}: act must return actions {list(want)} "
                f"([B, horizon, 7]), got {list(actions.shape)}"
            )
        return actions.astype(jnp.float32)

    def _run(
        self, params: Any, state: State, tasks: jax.Array, keys: jax.Array, record: jax.Array
    ) -> dict[str, Any]:
        """The rollout program. state: batched reset states [B]; tasks: int32 [B, S] the
        subtask ids per world (S = 1 without `switch`); keys: per-world policy keys [B];
        record: bool [] whether to fill the frame buffer. See `Engine` for the outputs."""
        cfg, policy, k = self.config, self.policy, self.policy.horizon
        tasks = jnp.asarray(tasks, jnp.int32)
        batch = state.done.shape[0]
        if tasks.ndim != 2 or tasks.shape[0] != batch:
            raise ValueError(f"Engine.run: tasks must be int32 [{batch}, S], got {tasks.shape}")
        num_sub = tasks.shape[1]
        if num_sub > 1 and self.switch is None:
            raise ValueError(f"Engine.run: {num_sub} subtasks per world need a `switch` function")
        switch = None if self.switch is None else jax.vmap(self.switch)
        if switch is not None:  # the first subtask, measured from the state as it is now
            state = switch(state, tasks[:, 0])
        frames = self.frames(num_sub)
        # Without a separate renderer, images come from the step itself, on every step.
        step_images = (policy.images or frames > 0) and self.renderer is None
        step = jax.vmap(functools.partial(self.env.step, render=step_images))
        init_keys, act_keys = split_keys(keys, 1)
        on = jnp.ones(batch, bool)
        zeros = jnp.zeros(batch, jnp.int32)
        inp = self._inputs(state, on, on, zeros)
        policy_state = policy.init(params, inp, init_keys)
        ee = jax.vmap(self.ee_pose)(state)

        rec = min(cfg.record_worlds, batch)
        view = f"rgb/{cfg.record_view}"
        if frames and view not in state.obs:
            raise ValueError(
                f"Engine: recording needs observation {view!r}; the env has {sorted(state.obs)}"
            )
        carry = {
            "i": jnp.int32(0),
            "state": state,
            "policy": policy_state,
            "plan": jnp.zeros((batch, k, ACTION_SIZE), jnp.float32),
            "slot": jnp.full(batch, k, jnp.int32),  # >= k: the plan is used up, call the policy
            "cmd": ee,  # the last commanded pose (keyframe mode)
            "kf_steps": zeros,
            "grip_steps": jnp.full(batch, cfg.keyframe.gripper_steps, jnp.int32),
            "new_task": on,
            "sub": zeros,
            "sub_steps": zeros,
            "sub_calls": zeros,
            "calls": zeros,
            "active": on,
            "success": jnp.zeros((batch, num_sub), bool),
            "first": jnp.full((batch, num_sub), -1, jnp.int32),
            "diverged": jnp.zeros(batch, bool),
            "renders": jnp.int32(0),
        }
        if frames:  # slot `frames` is a sink for the steps that record nothing
            image = state.obs[view][:rec]
            buffer = jnp.zeros((frames + 1,) + image.shape, image.dtype)
            c0 = jnp.full((frames + 1, rec), -1, jnp.int32)
            carry["frames"] = buffer.at[0].set(jnp.where(record, image, 0))
            carry["frame_sub"] = c0.at[0].set(jnp.where(record, 0, -1))
        limit = num_sub * cfg.max_steps

        def body(c: dict) -> dict:
            c = dict(c)
            # 1. Worlds whose plan is used up (or that start a subtask) call the policy.
            active = c["active"]
            need = active & (c["slot"] >= k)

            def plan(c: dict) -> dict:
                c = dict(c)
                inp = self._inputs(c["state"], c["new_task"], need, c["sub_steps"])
                rng = jax.vmap(jax.random.fold_in)(act_keys, c["calls"])
                actions, new_policy = policy.act(params, c["policy"], inp, rng)
                actions = self._check_actions(actions, batch)
                c["plan"] = jnp.where(need[:, None, None], actions, c["plan"])
                c["policy"] = tree_where(need, new_policy, c["policy"])
                c["slot"] = jnp.where(need, 0, c["slot"])
                c["kf_steps"] = jnp.where(need, 0, c["kf_steps"])
                c["calls"] = c["calls"] + need
                c["sub_calls"] = c["sub_calls"] + need
                c["new_task"] = c["new_task"] & ~need
                return c

            c = jax.lax.cond(jnp.any(need), plan, lambda c: c, c)
            # 2. This step's action: the current dense action, or the command moving toward the
            # current keyframe.
            slot = jnp.minimum(c["slot"], k - 1)
            target = jnp.take_along_axis(c["plan"], slot[:, None, None], axis=1)[:, 0]
            if policy.mode == "dense":
                action = target
            else:
                changed = jnp.abs(target[:, 6] - c["cmd"][:, 6]) > 1e-6
                action, arrived = _move(c["cmd"], target, cfg.keyframe, self.dt)
                grip_steps = jnp.where(changed, 0, c["grip_steps"] + 1)
                c["cmd"] = jnp.where(active[:, None], action, c["cmd"])
                c["grip_steps"] = jnp.where(active, grip_steps, c["grip_steps"])

            # 3. Step; score against the subtask's start; budgets.
            old = c["state"]
            new = tree_where(active, step(old, action), old)  # finished worlds hold still
            metrics = new.metrics
            hit = active & (metrics["success"] > 0)
            bad = metrics.get("diverged", jnp.zeros(batch, jnp.float32))
            diverged = active & (bad > 0) & ~hit
            sub_steps = c["sub_steps"] + active
            timeout = active & ~hit & (sub_steps >= cfg.max_steps)
            here = jax.nn.one_hot(c["sub"], num_sub, dtype=bool)
            c["success"] = c["success"] | (here & hit[:, None])
            c["first"] = jnp.where(here & hit[:, None], sub_steps[:, None], c["first"])
            c["diverged"] = c["diverged"] | diverged

            # 4. Move on to the next action / keyframe.
            if policy.mode == "dense":
                advance = active
            else:
                ee = jax.vmap(self.ee_pose)(new)
                close = jnp.linalg.norm(ee[:, :3] - target[:, :3], axis=-1) < cfg.keyframe.pos_tol
                turn = rotation_error(euler_to_mat(target[:, 3:6]), euler_to_mat(ee[:, 3:6]))
                aligned = jnp.linalg.norm(turn, axis=-1) < cfg.keyframe.rot_tol
                settled = c["grip_steps"] >= cfg.keyframe.gripper_steps
                kf_steps = c["kf_steps"] + 1
                advance = active & (
                    (arrived & close & aligned & settled) | (kf_steps >= cfg.keyframe.max_steps)
                )
                c["kf_steps"] = jnp.where(advance, 0, jnp.where(active, kf_steps, c["kf_steps"]))
            c["slot"] = c["slot"] + advance

            # 5. End the world, or start its next subtask without a reset.
            last = c["sub"] >= num_sub - 1
            moves_on = hit & ~last
            c["active"] = active & ~(diverged | timeout | (hit & last))
            if switch is not None:
                nxt = jnp.take_along_axis(tasks, jnp.minimum(c["sub"] + 1, num_sub - 1)[:, None], 1)
                new = jax.lax.cond(
                    jnp.any(moves_on),
                    lambda s: tree_where(moves_on, switch(s, nxt[:, 0]), s),
                    lambda s: s,
                    new,
                )
            c["sub"] = c["sub"] + moves_on
            c["sub_steps"] = jnp.where(moves_on, 0, sub_steps)
            c["sub_calls"] = jnp.where(moves_on, 0, c["sub_calls"])
            c["slot"] = jnp.where(moves_on, k, c["slot"])
            c["new_task"] = c["new_task"] | moves_on
            if cfg.max_calls:  # a world whose call budget is spent fails instead of calling again
                spent = c["active"] & (c["slot"] >= k) & (c["sub_calls"] >= cfg.max_calls)
                c["active"] = c["active"] & ~spent

            # 6. Render only if some world calls the policy next step, or a frame is due.
            i = c["i"] + 1
            due = jnp.bool_(False)
            if frames:
                due = record & (i % cfg.record_every == 0)
            if self.renderer is not None and policy.images:
                wanted = due | jnp.any(c["active"] & (c["slot"] >= k))

                def render(s: State) -> State:
                    return s.replace(obs={**s.obs, **self.renderer(s)})

                new = jax.lax.cond(wanted, render, lambda s: s, new)
                c["renders"] = c["renders"] + wanted
            elif self.renderer is not None and frames:  # only the recorded worlds need images

                def render_recorded(s: State) -> State:
                    images = self.renderer(jax.tree.map(lambda x: x[:rec], s))
                    return s.replace(
                        obs={**s.obs, **{n: s.obs[n].at[:rec].set(v) for n, v in images.items()}}
                    )

                new = jax.lax.cond(due, render_recorded, lambda s: s, new)
                c["renders"] = c["renders"] + due
            if frames:
                f = jnp.where(due, i // cfg.record_every, frames)
                live = jnp.where(active[:rec], c["sub"][:rec], -1)
                c["frames"] = jax.lax.dynamic_update_index_in_dim(
                    c["frames"], new.obs[view][:rec], f, 0
                )
                c["frame_sub"] = c["frame_sub"].at[f].set(live)
            c["state"] = new
            c["i"] = i
            return c

        def cond(c: dict) -> jax.Array:
            return (c["i"] < limit) & jnp.any(c["active"])

        c = jax.lax.while_loop(cond, body, carry)
        out = {
            "success": c["success"],  # bool [B, S]
            "first": c["first"],  # int32 [B, S] steps to each subtask's success, -1 = none
            "completed": jnp.sum(jnp.cumprod(c["success"].astype(jnp.int32), axis=1), axis=1),
            "diverged": c["diverged"],  # bool [B]
            "calls": c["calls"],  # int32 [B] policy calls
            "steps": c["i"],  # int32 [] loop iterations (the slowest world's steps)
            "renders": c["renders"],  # int32 [] steps after which the batch was rendered
            "policy_state": c["policy"],
            "state": c["state"],  # the final states (the donated input's buffers)
        }
        if frames:
            out["frames"] = c["frames"][:frames]  # uint8 [F, R, H, W, 3]: frame f at step f * every
            out["frame_sub"] = c["frame_sub"][:frames]  # int32 [F, R] subtask shown, -1 = none
        return out


# ------------------------------------------------------------------------------- chunking


def run_chunked(
    num: int,
    chunk: int,
    fn: Callable[[np.ndarray, int], dict[str, np.ndarray]],
    progress: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    multiple: int = 1,
    stop: Callable[[], bool] | None = None,
) -> dict[str, np.ndarray]:
    """Run episodes 0..num-1 through `fn(indices, chunk_number) -> {name: [chunk, ...]}` in
    chunks of `chunk` (0 or >= num: one chunk), rounded up to a multiple of `multiple` (an
    engine's `world_multiple`). Chunks short of that size (the last one) are padded with copies
    of their first index so that every call has the same shape (one compiled program); padded
    rows are dropped. Returns every output concatenated over episodes; `progress(done, partial)`
    after each chunk. When `stop()` is true after a chunk, the chunks done so far are returned.
    """
    if num < 1:
        raise ValueError(f"run_chunked: need at least one episode, got {num}")
    if chunk < 0:
        raise ValueError(f"run_chunked: chunk must be >= 0 (0 = all at once), got {chunk}")
    if multiple < 1:
        raise ValueError(f"run_chunked: multiple must be >= 1, got {multiple}")
    chunk = num if chunk == 0 else min(chunk, num)
    chunk = -(-chunk // multiple) * multiple
    parts: list[dict[str, np.ndarray]] = []
    for n, lo in enumerate(range(0, num, chunk)):
        indices = np.arange(lo, min(lo + chunk, num))
        valid = len(indices)
        padded = np.concatenate([indices, np.full(chunk - valid, indices[0])])
        out = fn(padded, n)
        parts.append({key: np.asarray(v)[:valid] for key, v in out.items()})
        if progress is not None:
            progress(lo + valid, {key: np.concatenate([p[key] for p in parts]) for key in out})
        if stop is not None and stop():
            break
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}


def episode_keys(seed: int, stream: int, indices: np.ndarray) -> jax.Array:
    """Typed keys [N] of episodes `indices`: fold_in(fold_in(key(seed), stream), index).

    A function of (seed, stream, index) only, so an episode is the same whatever its chunk. The
    extra `stream` fold keeps evaluation episodes apart from data-generation episodes, which use
    fold_in(key(seed), index) (`vla3d_jax.data.sim`), for every seed."""
    base = jax.random.fold_in(jax.random.key(seed), stream)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices, jnp.uint32))
