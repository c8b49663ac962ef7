"""Wrappers that compose over any `Env` and keep the `State` type: batching, episode limit,
auto-reset.

The usual stack for training or batched evaluation, innermost first (what `wrap` builds):

    env = EpisodeWrapper(env, episode_length=360)   # per world: steps, truncation
    env = BatchWrapper(env, batch_size=64)          # vmap over worlds
    env = AutoResetWrapper(env)                     # fresh episodes for finished worlds
    step = jax.jit(env.step, donate_argnums=0)

`AutoResetWrapper` outside the batch is the cheap order: it resets under a `lax.cond` that runs
only when some world is done. Under a `vmap` that cond would turn into a select that pays for a
reset every step.
"""

import functools
from typing import Any

import jax
import jax.numpy as jnp

from envs_mjx.env import Env, State, key_batch_shape, split_keys, strongly_typed, tree_where


class Wrapper(Env):
    """Forwards everything to the wrapped env; subclasses override what they change."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array, **kwargs: Any) -> State:
        return self.env.step(state, action, **kwargs)

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def observation_spec(self) -> dict[str, jax.ShapeDtypeStruct]:
        return self.env.observation_spec  # per world: no wrapper changes observations

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __getattr__(self, name: str) -> Any:
        # Only reached for attributes the wrapper lacks (config, model, task hooks, ...).
        if name == "env":  # not set yet (e.g. during unpickling): avoid infinite recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.env!r})"


class BatchWrapper(Wrapper):
    """Vectorises an env over a leading world axis with `jax.vmap`.

    `reset(rng)` takes keys [B] (typed) / [B, 2] (raw), or one key that is split into
    `batch_size` worlds. `step(state, action)` takes a batched state and actions [B, A].
    """

    def __init__(self, env: Env, batch_size: int | None = None):
        super().__init__(env)
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = batch_size

    def reset(self, rng: jax.Array) -> State:
        if not key_batch_shape(rng):
            if self.batch_size is None:
                raise ValueError(
                    "BatchWrapper.reset got one key but has no batch_size: pass keys [B] "
                    "(jax.random.split(key, B)) or construct it with batch_size=B"
                )
            rng = jax.random.split(rng, self.batch_size)
        elif self.batch_size is not None and key_batch_shape(rng) != (self.batch_size,):
            raise ValueError(
                f"BatchWrapper.reset: keys for {list(key_batch_shape(rng))} worlds, but "
                f"batch_size is {self.batch_size}"
            )
        return jax.vmap(self.env.reset)(rng)

    def step(self, state: State, action: jax.Array, **kwargs: Any) -> State:
        action = jnp.asarray(action, jnp.float32)
        batch = state.done.shape
        if action.shape != batch + (self.action_size,):
            raise ValueError(
                f"BatchWrapper.step: actions must have shape {list(batch + (self.action_size,))}"
                f", got {list(action.shape)}"
            )
        return jax.vmap(functools.partial(self.env.step, **kwargs))(state, action)


class EpisodeWrapper(Wrapper):
    """Ends episodes after `episode_length` env steps; repeats each action `action_repeat` times.

    Adds `info["steps"]` (int32 [], env steps since reset) and `info["truncation"]` (f32 [],
    1.0 when the time limit, not the task, ended the episode). Within a repeat, a world that
    finishes stops: later repeats neither move it nor add reward. Rewards of repeats are summed.
    """

    def __init__(self, env: Env, episode_length: int, action_repeat: int = 1):
        super().__init__(env)
        if episode_length < 1 or action_repeat < 1:
            raise ValueError(
                f"need episode_length, action_repeat >= 1, got {episode_length}, {action_repeat}"
            )
        self.episode_length = episode_length
        self.action_repeat = action_repeat

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        info = {
            **state.info,
            "steps": jnp.zeros(state.done.shape, jnp.int32),
            "truncation": jnp.zeros(state.done.shape, jnp.float32),
        }
        return state.replace(info=info)

    def step(self, state: State, action: jax.Array, **kwargs: Any) -> State:
        if self.action_repeat == 1:
            new = self.env.step(state, action, **kwargs)
        else:
            new = self._repeat(state, action, **kwargs)
        steps = state.info["steps"] + self.action_repeat
        over = steps >= self.episode_length
        # Truncation only when the task itself did not end the episode on this very step.
        truncation = jnp.where(over, 1.0 - new.done, 0.0).astype(jnp.float32)
        done = jnp.where(over, 1.0, new.done).astype(jnp.float32)
        info = {**new.info, "steps": steps.astype(jnp.int32), "truncation": truncation}
        return new.replace(done=done, info=info)

    def _repeat(self, state: State, action: jax.Array, **kwargs: Any) -> State:
        def body(carry: tuple[State, jax.Array, jax.Array], _) -> tuple[Any, None]:
            prev, total, ended = carry
            new = self.env.step(prev, action, **kwargs)
            new = tree_where(ended, prev, new)  # a finished world stays as it ended
            total = total + jnp.where(ended, 0.0, new.reward)
            return (new, total, ended | (new.done > 0)), None

        zero = jnp.zeros_like(state.reward)
        init = (state, zero, jnp.zeros(state.done.shape, bool))
        (new, total, ended), _ = jax.lax.scan(body, init, None, length=self.action_repeat)
        return new.replace(reward=total, done=ended.astype(jnp.float32))


FINAL_OBS = "final_obs"
FINAL_METRICS = "final_metrics"
RESET_RNG = "reset_rng"


class AutoResetWrapper(Wrapper):
    """Starts a fresh episode in every world whose step ended one (`done`), in the same step.

    The returned state follows the Gym vector-env convention: `reward`, `done` and the
    `transition_keys` of info (default `truncation`) describe the transition just taken; `data`,
    `obs`, `metrics` and the rest of `info` belong to the new episode's first state. The finished
    episode's last observation and metrics stay in `info["final_obs"]` / `info["final_metrics"]`
    (for worlds that did not finish, they equal `obs` / `metrics`; `final_obs=False` drops the
    observation copy, which holds images). Each world's next-episode key lives in
    `info["reset_rng"]` and is split at every reset, so episodes are reproducible from the seed.
    Worlds that are not done come out bit-identical to a plain step.
    """

    def __init__(
        self, env: Env, final_obs: bool = True, transition_keys: tuple[str, ...] = ("truncation",)
    ):
        super().__init__(env)
        self.final_obs = final_obs
        self.transition_keys = transition_keys

    @property
    def _own_keys(self) -> tuple[str, ...]:
        return (RESET_RNG, FINAL_METRICS) + ((FINAL_OBS,) if self.final_obs else ())

    def reset(self, rng: jax.Array) -> State:
        episode_rng, next_rng = split_keys(rng, len(key_batch_shape(rng)))
        state = self.env.reset(episode_rng)
        batch = state.done.shape
        if batch and not key_batch_shape(rng):  # the inner env split one key into worlds
            next_rng = jax.random.split(next_rng, batch)
        info = {**state.info, RESET_RNG: next_rng, FINAL_METRICS: state.metrics}
        if self.final_obs:
            info[FINAL_OBS] = state.obs
        return strongly_typed(state.replace(info=info))

    def step(self, state: State, action: jax.Array, **kwargs: Any) -> State:
        rng = state.info[RESET_RNG]
        inner_info = {k: v for k, v in state.info.items() if k not in self._own_keys}
        new = self.env.step(state.replace(info=inner_info), action, **kwargs)
        done = new.done > 0

        def fresh(_) -> tuple[Any, jax.Array]:
            episode_rng, next_rng = split_keys(rng, done.ndim)
            first = self.env.reset(episode_rng)
            if jax.tree.structure(first.info) != jax.tree.structure(new.info):
                raise ValueError(
                    f"{type(self.env).__name__}: info keys differ between reset "
                    f"({sorted(first.info)}) and step ({sorted(new.info)})"
                )
            picked = tree_where(
                done,
                (first.data, first.obs, first.metrics, first.info),
                (new.data, new.obs, new.metrics, new.info),
            )
            return picked, tree_where(done, next_rng, rng)

        def keep(_) -> tuple[Any, jax.Array]:
            return (new.data, new.obs, new.metrics, new.info), rng

        # Skips the reset (e.g. a rendering one) on steps where no world finished.
        (data, obs, metrics, info), rng = jax.lax.cond(jnp.any(done), fresh, keep, None)
        info = {**info, **{k: new.info[k] for k in self.transition_keys if k in new.info}}
        info |= {RESET_RNG: rng, FINAL_METRICS: new.metrics}
        if self.final_obs:
            info[FINAL_OBS] = new.obs
        return strongly_typed(State(data, obs, new.reward, new.done, metrics, info))


def wrap(
    env: Env,
    *,
    episode_length: int | None = None,
    action_repeat: int = 1,
    batch_size: int | None = None,
    auto_reset: bool = True,
    final_obs: bool = True,
) -> Env:
    """The standard stack: Episode (if `episode_length`) -> Batch (if `batch_size`) -> AutoReset."""
    if episode_length is not None:
        env = EpisodeWrapper(env, episode_length, action_repeat)
    elif action_repeat != 1:
        raise ValueError("action_repeat needs episode_length (EpisodeWrapper repeats actions)")
    if batch_size is not None:
        env = BatchWrapper(env, batch_size)
    if auto_reset:
        env = AutoResetWrapper(env, final_obs=final_obs)
    return env
