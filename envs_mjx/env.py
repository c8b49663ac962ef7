"""The environment API: a `State` pytree and an `Env` with pure `reset` / `step` (Brax shape).

Every environment, physics or not, is a pair of pure functions over one world:

    state = env.reset(rng)            # rng: a PRNG key (typed `jax.random.key` or raw uint32[2])
    state = env.step(state, action)   # action: f32 [env.action_size]

Both `jit` and `vmap`; wrappers (`envs_mjx.wrappers`) add batching, episode limits and
auto-reset and keep the `State` type. Conventions, shared by every environment and wrapper:

* `obs` is a flat dict. Image keys carry a view name: `rgb/<view>` uint8 [H, W, 3],
  `depth/<view>` f32 [H, W] (metric z-depth, +inf where a ray hits nothing), `seg/<view>` int32
  [H, W] (object id, 0 = background), `K/<view>` f32 [3, 3] and `cam2world/<view>` f32 [4, 4] in
  the `vla3d_jax.geometry` convention. `proprio` is f32 [P]. Environments add their own keys.
* `reward` is f32 [] and `done` is f32 [] (1.0 = the episode ended, by success, failure or
  truncation), like Brax: floats mix into returns without casts.
* `metrics` holds f32 [] scalars whose names double as logged metric keys (`success`,
  `diverged`, ...); the dict has the same keys at reset and at every step.
* `info` holds everything else a step needs (counters, task state, goal); its structure is also
  fixed from reset on, so that `lax.scan` and `jnp.where` over states work.
* No leaf is weakly typed: a weak f32 from `reset` meeting a strong one from `step` would make a
  jitted step trace twice (see `strongly_typed`).

Sizes are derived from the functions (`jax.eval_shape(env.reset, key)`), never written by hand.
"""

import abc
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from jax.typing import ArrayLike
from mujoco import mjx

Obs = dict[str, jax.Array]
Metrics = dict[str, jax.Array]


@struct.dataclass
class State:
    """One world's state (or a batch of them, every leaf with leading batch axes)."""

    data: Any  # the simulator state: an `mjx.Data`, or any pytree for a non-physics env
    obs: Obs  # observation dict, see the module docstring for the key conventions
    reward: jax.Array  # f32 [] reward of the transition that led here
    done: jax.Array  # f32 [] 1.0 when that transition ended the episode
    metrics: Metrics  # f32 [] scalars, same keys at reset and step
    info: dict[str, Any]  # counters and task state; fixed structure


def strongly_typed(tree: Any) -> Any:
    """`tree` with every weakly typed leaf (Python scalars, `jnp.asarray(1.0)`) made strong.

    A weak-typed leaf in a state that a jitted step consumes makes its input signature differ
    between the state from `reset` and the state from `step`, so the step compiles twice (the
    `mjx.step` / `data.time` pitfall, mujoco issue 2306). Strong leaves pass through untouched.
    """

    def strong(x: Any) -> Any:
        if not isinstance(x, jax.Array):
            x = jnp.asarray(x)
        # Typed PRNG key arrays are never weak (and have no weak_type attribute outside jit).
        return jnp.asarray(x, dtype=x.dtype) if getattr(x, "weak_type", False) else x

    return jax.tree.map(strong, tree)


def tree_where(cond: jax.Array, x: Any, y: Any) -> Any:
    """Select per world between two pytrees of the same structure: `x` where `cond`, else `y`.

    cond: bool [*B] (any float is read as a bool); each leaf: [*B, ...]. The condition is
    broadcast over the trailing axes of every leaf, so one world's values never reach another.
    """
    cond = jnp.asarray(cond).astype(bool)

    def where(a: jax.Array, b: jax.Array) -> jax.Array:
        c = cond.reshape(cond.shape + (1,) * (jnp.ndim(a) - cond.ndim))
        return jnp.where(c, a, b)

    return jax.tree.map(where, x, y)


def key_batch_shape(rng: jax.Array) -> tuple[int, ...]:
    """The batch shape of PRNG keys: () for one key (typed [] or raw uint32 [2])."""
    if jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return tuple(rng.shape)
    if rng.ndim < 1 or rng.shape[-1] != 2:
        raise ValueError(f"expected PRNG keys (typed, or raw uint32 [..., 2]), got {rng.shape}")
    return tuple(rng.shape[:-1])


def split_keys(rng: jax.Array, batch_ndim: int, num: int = 2) -> list[jax.Array]:
    """`num` fresh keys per world from keys with `batch_ndim` leading batch axes."""
    split = functools.partial(jax.random.split, num=num)
    for _ in range(batch_ndim):
        split = jax.vmap(split)
    keys = split(rng)
    return [jnp.take(keys, i, axis=batch_ndim) for i in range(num)]


def spec_key() -> jax.Array:
    """The key used to derive specs with `jax.eval_shape`; shapes never depend on its value."""
    return jax.random.PRNGKey(0)


class Env(abc.ABC):
    """A pure environment over one world. Subclasses implement `reset`, `step`, `action_size`.

    Specs come from `jax.eval_shape(self.reset, key)` and are cached. `observation_spec` is per
    world, also through a batching wrapper (wrappers never change observations); `state_spec` is
    the spec of whatever `self.reset(key)` returns.
    """

    @abc.abstractmethod
    def reset(self, rng: jax.Array) -> State:
        """A fresh episode's first state, drawn from the reset distribution with `rng`."""

    @abc.abstractmethod
    def step(self, state: State, action: jax.Array) -> State:
        """Advance by one control step. action: f32 [action_size].

        Envs with images also take a static keyword `render: bool` (jit with
        `static_argnames="render"` or bind it with `functools.partial`); wrappers forward it.
        """

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        """Length of the action vector."""

    @functools.cached_property
    def state_spec(self) -> State:
        """`State` of `jax.ShapeDtypeStruct`s of one world's reset state."""
        return jax.eval_shape(self.reset, spec_key())

    @property
    def observation_spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        """Shape and dtype of each observation key."""
        return dict(self.state_spec.obs)

    @property
    def observation_size(self) -> dict[str, tuple[int, ...]]:
        """Shape of each observation key."""
        return {k: tuple(v.shape) for k, v in self.observation_spec.items()}

    @property
    def unwrapped(self) -> "Env":
        """The innermost environment under any wrappers."""
        return self


def check_action(action: jax.Array, size: int, env: Env) -> jax.Array:
    """`action` as f32 [size], or a ValueError naming the environment and the shape expected.

    Runs at trace time, so a wrong shape fails before anything is compiled.
    """
    action = jnp.asarray(action, jnp.float32)
    if action.shape != (size,):
        raise ValueError(
            f"{type(env).__name__}.step: action must have shape [{size}] for one world, got "
            f"{action.shape} (batch worlds with envs_mjx.wrappers.BatchWrapper)"
        )
    return action


def as_metrics(metrics: dict[str, Any]) -> Metrics:
    """Metric values as f32 [] arrays, or a ValueError naming a non-scalar one."""
    out = {}
    for name, value in metrics.items():
        value = jnp.asarray(value, jnp.float32)
        if value.shape != ():
            raise ValueError(f"metric {name!r} must be a scalar per world, got {value.shape}")
        out[name] = value
    return out


# ---------------------------------------------------------------------------------- MJX worlds


@dataclasses.dataclass(frozen=True)
class MjxEnvConfig:
    """Fields every physics environment has; task configs subclass this and add their own."""

    n_substeps: int = 1  # physics steps per control step in the default (motor) control
    render_on_step: bool = True  # `step` renders images unless called with render=False
    qpos_bound: float = 1e3  # |qpos| beyond this (m or rad) counts as physics divergence
    qvel_bound: float = 1e4  # |qvel| beyond this (m/s or rad/s) counts as physics divergence
    terminate_on_success: bool = True  # the default `done` hook ends an episode on success

    def __post_init__(self):
        if self.n_substeps < 1:
            raise ValueError(f"n_substeps must be >= 1, got {self.n_substeps}")
        if not (self.qpos_bound > 0 and self.qvel_bound > 0):
            raise ValueError(f"bounds must be > 0, got {self.qpos_bound=} {self.qvel_bound=}")


Control = Callable[[mjx.Data, jax.Array], mjx.Data]
Renderer = Callable[[mjx.Model, mjx.Data, dict[str, Any]], Obs]


def split_views(images: dict[str, jax.Array], views: tuple[str, ...]) -> Obs:
    """Stacked views {"rgb": [V, H, W, 3], ...} -> observation keys {"rgb/<view>": [H, W, 3]}.

    Adapts `envs_mjx.camera.render`, which returns every view stacked, to the obs convention.
    """
    return {f"{k}/{view}": v[i] for k, v in images.items() for i, view in enumerate(views)}


RESET_DATA = "reset_data"  # info key: the episode's reset data, the fallback after divergence


class MjxEnv(Env):
    """Base class of the MJX environments: one compiled model, behaviour through hooks.

    A task overrides the hooks it needs (all pure, over one world, no batch axes):

    * `reset_data(rng) -> mjx.Data`: the reset distribution; set qpos/qvel/ctrl/mocap (start
      from `self.make_data(...)`); `reset` runs `mjx.forward` on it, so derived fields are valid.
    * `reset_info(rng, data) -> dict`: task state drawn at reset (goal, variation, start poses).
    * `control(data, action) -> mjx.Data`: one control step, physics substeps included. Default:
      the `control` callable given to the constructor (the arm's IK `control_step`), else
      `action` written to `ctrl` (clipped to ctrlrange) and `n_substeps` of `mjx.step`.
    * `update_info(prev_data, data, info) -> info`: task state after a step (toggles, latches).
    * `observe(data, info) -> obs`: cheap observations, every step. Default: `proprio` = qpos|qvel.
    * `render(data, info) -> obs`: image observations. Default: the `renderer` callable given to
      the constructor (`renderer(model, data, info) -> {"rgb/<view>": ..., ...}`), else none.
      A step called with render=False keeps the previous images (so the obs structure is fixed).
    * `metrics(data, info) -> dict`: named f32 [] terms; `success` is the task's success.
    * `reward(data, action, info, metrics) -> f32 []`: default `metrics["success"]` (or 0).
    * `done(data, info, metrics) -> f32 []`: default success if `terminate_on_success`.

    Physics divergence: after the control step, a world whose qpos/qvel is not finite or exceeds
    the config's bounds (or whose act is not finite) gets its episode's reset data back
    (`info["reset_data"]`, a per-world `jnp.where`, so no NaN reaches another world or a later
    step), `done` = 1, reward 0, every metric 0 except `metrics["diverged"]` = 1. Summing
    `diverged` over worlds and steps counts divergences.
    """

    def __init__(
        self,
        model: mujoco.MjModel | mjx.Model,
        config: MjxEnvConfig = MjxEnvConfig(),
        *,
        mjx_model: mjx.Model | None = None,
        control: Control | None = None,
        renderer: Renderer | None = None,
        action_size: int | None = None,
    ):
        """`model`: the MuJoCo model (kept as `mj_model`, e.g. for `mujoco.Renderer`) or an MJX
        one; `mjx_model`: its MJX counterpart when already put (e.g. `Scene.mjx_model`), else
        `mjx.put_model(model, impl="jax")`. `action_size` defaults to the number of actuators
        and must be given with a custom `control`."""
        self.mj_model = model if isinstance(model, mujoco.MjModel) else None
        if mjx_model is None:
            is_mj = self.mj_model is not None
            mjx_model = mjx.put_model(model, impl="jax") if is_mj else model
        self.model = mjx_model
        self.config = config
        self._control = control
        self._renderer = renderer
        if action_size is None and control is not None:
            raise ValueError("a custom control callable needs action_size")
        self._action_size = int(self.model.nu if action_size is None else action_size)

    @property
    def action_size(self) -> int:
        return self._action_size

    @property
    def dt(self) -> float:
        """Seconds of simulated time per control step of the default control."""
        return float(self.model.opt.timestep) * self.config.n_substeps

    # ------------------------------------------------------------------------------- hooks

    def make_data(self, **fields: ArrayLike) -> mjx.Data:
        """`mjx.make_data` with `fields` (qpos=..., qvel=..., ...) set, cast to each field's dtype
        (strongly typed), shape-checked."""
        data = mjx.make_data(self.model)
        updates = {}
        for name, value in fields.items():
            old = getattr(data, name)
            value = jnp.asarray(value, old.dtype)
            if value.shape != old.shape:
                raise ValueError(f"make_data: {name} must be {old.shape}, got {value.shape}")
            updates[name] = value
        return data.replace(**updates)

    def reset_data(self, rng: jax.Array) -> mjx.Data:
        del rng
        return self.make_data(qpos=self.model.qpos0)

    def reset_info(self, rng: jax.Array, data: mjx.Data) -> dict[str, Any]:
        del rng, data
        return {}

    def control(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        if self._control is not None:
            return self._control(data, action)
        ctrl = action
        if self.model.nu:
            lo, hi = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
            ctrl = jnp.where(self.model.actuator_ctrllimited, jnp.clip(action, lo, hi), action)
        data = data.replace(ctrl=ctrl.astype(data.ctrl.dtype))
        return jax.lax.fori_loop(
            0, self.config.n_substeps, lambda _, d: mjx.step(self.model, d), data
        )

    def update_info(self, prev_data: mjx.Data, data: mjx.Data, info: dict) -> dict:
        del prev_data, data
        return info

    def observe(self, data: mjx.Data, info: dict) -> Obs:
        del info
        return {"proprio": jnp.concatenate([data.qpos, data.qvel])}

    def render(self, data: mjx.Data, info: dict) -> Obs:
        return {} if self._renderer is None else self._renderer(self.model, data, info)

    def metrics(self, data: mjx.Data, info: dict) -> dict[str, ArrayLike]:
        del data, info
        return {}

    def reward(self, data: mjx.Data, action: jax.Array, info: dict, metrics: Metrics) -> ArrayLike:
        del data, action, info
        return metrics.get("success", jnp.zeros((), jnp.float32))

    def done(self, data: mjx.Data, info: dict, metrics: Metrics) -> ArrayLike:
        del data, info
        if not self.config.terminate_on_success:
            return jnp.zeros((), jnp.float32)
        return metrics.get("success", jnp.zeros((), jnp.float32))

    # ------------------------------------------------------------------------- reset / step

    def is_diverged(self, data: mjx.Data) -> jax.Array:
        """bool []: qpos/qvel not finite or beyond the bounds, or act not finite."""
        # NaN compares false, so the bound tests also catch NaN and inf.
        ok = jnp.all(jnp.abs(data.qpos) <= self.config.qpos_bound)
        ok &= jnp.all(jnp.abs(data.qvel) <= self.config.qvel_bound)
        ok &= jnp.all(jnp.isfinite(data.act))
        return ~ok

    def _metrics(self, data: mjx.Data, info: dict) -> Metrics:
        metrics = as_metrics(self.metrics(data, info))
        if "diverged" in metrics:
            raise ValueError(f"{type(self).__name__}.metrics: 'diverged' is set by MjxEnv itself")
        return metrics

    def _observe(self, data: mjx.Data, info: dict, render: bool) -> Obs:
        obs = dict(self.observe(data, info))
        if render:
            images = self.render(data, info)
            if clash := obs.keys() & images.keys():
                raise ValueError(f"observe and render both return {sorted(clash)}")
            obs.update(images)
        return obs

    def reset(self, rng: jax.Array) -> State:
        rng_data, rng_info = jax.random.split(rng)
        data = strongly_typed(mjx.forward(self.model, self.reset_data(rng_data)))
        info = dict(self.reset_info(rng_info, data))
        obs = self._observe(data, info, render=True)
        metrics = self._metrics(data, info) | {"diverged": jnp.zeros((), jnp.float32)}
        info[RESET_DATA] = data
        zero = jnp.zeros((), jnp.float32)
        return strongly_typed(State(data, obs, zero, zero, metrics, info))

    def step(self, state: State, action: jax.Array, render: bool | None = None) -> State:
        """One control step. `render` (static) overrides `config.render_on_step`."""
        action = check_action(action, self.action_size, self)
        render = self.config.render_on_step if render is None else render
        # Hooks never see the fallback copy, so a hook that rebuilds info cannot drop it.
        safe_data = state.info[RESET_DATA]
        prev_info = {k: v for k, v in state.info.items() if k != RESET_DATA}
        data = self.control(state.data, action)
        diverged = self.is_diverged(data)
        data = tree_where(diverged, safe_data, data)
        info = dict(self.update_info(state.data, data, prev_info))
        # A diverged step must not update task state from the bad data either.
        info = tree_where(diverged, prev_info, info)
        # Keys that this step does not refresh (images when not rendering) keep their values.
        obs = {**state.obs, **self._observe(data, info, render)}
        metrics = self._metrics(data, info)
        reward = jnp.asarray(self.reward(data, action, info, metrics), jnp.float32)
        done = jnp.asarray(self.done(data, info, metrics), jnp.float32)
        # A diverged step is a failure: it scores nothing and ends the episode.
        metrics = {k: jnp.where(diverged, 0.0, v) for k, v in metrics.items()}
        metrics["diverged"] = diverged.astype(jnp.float32)
        reward = jnp.where(diverged, 0.0, reward)
        done = jnp.where(diverged, 1.0, done)
        info[RESET_DATA] = safe_data
        return strongly_typed(State(data, obs, reward, done, metrics, info))
