"""Environment API, wrappers and registry: every registered env jit-resets and steps with the
declared shapes; wrappers truncate, auto-reset and batch correctly; physics divergence stays in
its world; steps trace once and lower for TPU.

MJX compiles dominate the time, so each registered env is jitted once (batched, `_batched`) and
every test that needs it reuses that program; wrapper tests use the pure-JAX `point_reach`.
"""

import collections
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs_mjx
from envs_mjx import registry, wrappers
from envs_mjx.env import RESET_DATA, State, key_batch_shape, split_keys, split_views
from vla3d_jax.testing import assert_lowers

B = 4  # worlds per batch: small, so MJX tests stay cheap


def _one_per_program() -> list[str]:
    """Registered names, one per compiled program: the tasks of a scene suite (`<suite>/<task>`)
    share one step, so only the suite's first is compiled here; tests/test_tasks_<suite>.py
    covers every task of it through the traced task id."""
    first = {}
    for name in envs_mjx.ALL_TASKS:
        first.setdefault(name.split("/")[0] if "/" in name else name, name)
    return list(first.values())


def _host(tree):
    """A numpy copy of a pytree (typed keys as their raw data), safe from buffer donation."""

    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.array(x)

    return jax.tree.map(leaf, tree)


def _assert_tree_equal(a, b, what: str = "") -> None:
    """Bit-identical pytrees (NaN only equals NaN where both hold it)."""
    a, b = _host(a), _host(b)
    assert jax.tree.structure(a) == jax.tree.structure(b), what
    for (path, x), y in zip(
        jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True
    ):
        np.testing.assert_array_equal(x, y, err_msg=f"{what} {jax.tree_util.keystr(path)}")


def _assert_tree_close(a, b, what: str = "") -> None:
    """Equal pytrees up to float rounding: two separately compiled programs (a reset fused into a
    step, and a reset alone) may round differently in the last bit. Integers must match exactly."""
    a, b = _host(a), _host(b)
    assert jax.tree.structure(a) == jax.tree.structure(b), what
    for (path, x), y in zip(
        jax.tree_util.tree_leaves_with_path(a), jax.tree.leaves(b), strict=True
    ):
        msg = f"{what} {jax.tree_util.keystr(path)}"
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7, err_msg=msg)
        else:
            np.testing.assert_array_equal(x, y, err_msg=msg)


def _world(tree, i: int):
    return jax.tree.map(lambda x: x[i], tree)


@functools.cache
def _batched(name: str):
    """`name` batched over B worlds, with its jitted reset and donating step, and a counter of
    how often the step was traced. Cached: each MJX program compiles once per session."""
    env = wrappers.BatchWrapper(envs_mjx.make(name), B)
    traces = collections.Counter()

    def step(state: State, action: jax.Array) -> State:
        traces["step"] += 1  # runs only while tracing
        return env.step(state, action)

    return env, jax.jit(env.reset), jax.jit(step, donate_argnums=0), traces


def _actions(env, seed: int = 0) -> jax.Array:
    return jax.random.uniform(jax.random.key(seed), (B, env.action_size), minval=-1, maxval=1)


def _check_finite(name: str, state: State) -> None:
    for key, x in state.obs.items():
        x = np.asarray(x)
        if key.startswith("depth/"):  # +inf marks a ray that hit nothing; NaN never
            assert not np.isnan(x).any() and (x > 0).all(), f"{name}: obs {key}"
        elif x.dtype.kind == "f":
            assert np.isfinite(x).all(), f"{name}: obs {key} is not finite"
    for key, x in {**state.metrics, "reward": state.reward, "done": state.done}.items():
        assert np.isfinite(np.asarray(x)).all(), f"{name}: {key} is not finite"


@pytest.mark.parametrize("name", _one_per_program())
def test_every_registered_env_resets_and_steps(name):
    env, reset, step, _ = _batched(name)
    spec = env.observation_spec  # per world, from jax.eval_shape of the env's reset
    assert env.observation_size == {k: v.shape for k, v in spec.items()}
    state = reset(jax.random.key(0))
    assert jax.tree.structure(state) == jax.tree.structure(
        jax.eval_shape(env.reset, jax.random.key(0))
    )
    for key, s in spec.items():
        assert state.obs[key].shape == (B, *s.shape) and state.obs[key].dtype == s.dtype, key
    metric_keys = set(state.metrics)
    for i in range(3):
        _check_finite(name, state)
        # A weak leaf from reset meeting a strong one from step would make the step retrace.
        weak = [
            jax.tree_util.keystr(p)
            for p, x in jax.tree_util.tree_leaves_with_path(state)
            if getattr(x, "weak_type", False)
        ]
        assert not weak, f"{name}: weakly typed leaves {weak} after {i} steps"
        assert set(state.metrics) == metric_keys
        assert state.reward.shape == state.done.shape == (B,)
        assert state.reward.dtype == state.done.dtype == jnp.float32
        if i < 2:
            state = step(state, _actions(env, i))


def test_jitted_step_traces_once():
    # The MJX env (where a weakly typed data.time used to force a second compile) and the full
    # wrapper stack, whose auto-reset takes both branches of its cond over these calls.
    env, reset, step, traces = _batched("mjx_boxes")
    state = reset(jax.random.key(1))
    for i in range(3):
        state = step(state, _actions(env, i))
    assert traces["step"] == 1

    stack = wrappers.wrap(envs_mjx.make("point_reach"), episode_length=2, batch_size=B)
    count = collections.Counter()

    def counted(state, action):
        count["step"] += 1
        return stack.step(state, action)

    stack_step = jax.jit(counted, donate_argnums=0)
    state = jax.jit(stack.reset)(jax.random.key(0))
    for _ in range(5):  # episodes of 2 steps: resets happen on calls 2 and 4
        state = stack_step(state, jnp.zeros((B, 7)))
    assert count["step"] == 1
    assert int(state.info["steps"][0]) == 1


@pytest.mark.parametrize("name", _one_per_program())
def test_reset_and_step_lower_for_tpu(name):
    env = envs_mjx.make(name)
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    assert_lowers(env.reset, key)
    action = jax.ShapeDtypeStruct((env.action_size,), jnp.float32)
    assert_lowers(env.step, env.state_spec, action)


def test_wrapped_stack_lowers_for_tpu():
    stack = wrappers.wrap(envs_mjx.make("point_reach_pixels"), episode_length=8, batch_size=B)
    assert_lowers(stack.reset, jax.random.key(0))
    action = jax.ShapeDtypeStruct((B, 7), jnp.float32)
    assert_lowers(stack.step, stack.state_spec, action)


# --------------------------------------------------------------------------- divergence


def _run_boxes(inject, steps: int = 3) -> tuple[State, list[State]]:
    env, reset, step, _ = _batched("mjx_boxes")
    state = reset(jax.random.key(7))
    first = _host(state)
    state = state.replace(data=inject(state.data))
    actions = jnp.tile(jnp.array([[1.0, 0.2]]), (B, 1))  # push towards the boxes
    out = []
    for _ in range(steps):
        state = step(state, actions)
        out.append(_host(state))  # copied before the next call donates it
    return first, out


def test_divergence_stays_in_its_world():
    first, clean = _run_boxes(lambda d: d)
    _, nan = _run_boxes(lambda d: d.replace(qvel=d.qvel.at[0, 3].set(jnp.nan)))
    _, far = _run_boxes(lambda d: d.replace(qpos=d.qpos.at[2, 4].set(1e4)))  # beyond qpos_bound

    assert all(s.metrics["diverged"].sum() == 0 for s in clean)
    assert (clean[-1].data.qpos[:, 0] > first.data.qpos[:, 0]).all()  # the pusher moved
    for run, bad in ((nan, 0), (far, 2)):
        others = [i for i in range(B) if i != bad]
        for t in range(len(run)):  # the healthy worlds evolve bit-identically
            _assert_tree_equal(_world(run[t], others), _world(clean[t], others), f"step {t}")
        hit = run[0]
        assert hit.done[bad] == 1 and hit.metrics["diverged"][bad] == 1
        assert hit.reward[bad] == 0 and hit.metrics["success"][bad] == 0
        # The bad world restarts from its episode's reset data: finite, and it steps on cleanly.
        _assert_tree_equal(_world(hit.data, bad), _world(first.data, bad), "fallback")
        assert all(np.isfinite(x).all() for x in jax.tree.leaves(_world(hit.obs, bad)))
        assert sum(float(s.metrics["diverged"].sum()) for s in run) == 1  # counted once
        assert np.isfinite(run[-1].data.qvel[bad]).all() and run[-1].done[bad] == 0


# ------------------------------------------------------------------------------ wrappers


def test_episode_wrapper_truncates_at_the_limit():
    env = wrappers.EpisodeWrapper(envs_mjx.make("point_reach", terminate_on_success=False), 4)
    state, step = jax.jit(env.reset)(jax.random.key(0)), jax.jit(env.step)
    done, truncation, steps = [], [], []
    for _ in range(5):
        state = step(state, jnp.zeros(7))
        done.append(float(state.done))
        truncation.append(float(state.info["truncation"]))
        steps.append(int(state.info["steps"]))
    assert done == [0, 0, 0, 1, 1] and truncation == [0, 0, 0, 1, 1] and steps == [1, 2, 3, 4, 5]


def test_episode_end_by_the_task_is_not_a_truncation():
    env = wrappers.EpisodeWrapper(envs_mjx.make("point_reach", max_speed=100.0), 1)
    state = env.reset(jax.random.key(0))
    reached = env.step(state, jnp.concatenate([state.info["goal"], jnp.zeros(4)]))
    assert reached.done == 1 and reached.info["truncation"] == 0
    timed_out = env.step(state, state.obs["proprio"])  # stay where it is
    assert timed_out.done == 1 and timed_out.info["truncation"] == 1


def test_action_repeat_steps_several_times_and_stops_at_done():
    base = envs_mjx.make("point_reach", terminate_on_success=False)
    repeated = wrappers.EpisodeWrapper(base, episode_length=6, action_repeat=2)
    state = repeated.reset(jax.random.key(0))
    action = jnp.array([0.3, 0.3, 0.4, 0, 0, 0, 0])  # a far corner: the point keeps moving
    once = base.step(base.step(state, action), action)
    twice = repeated.step(state, action)
    np.testing.assert_array_equal(twice.data["pos"], once.data["pos"])
    assert twice.info["steps"] == 2
    np.testing.assert_allclose(twice.reward, base.step(state, action).reward + once.reward)
    # Reaching the goal on the first repeat: the second neither moves it nor adds reward.
    fast = envs_mjx.make("point_reach", max_speed=100.0)
    env = wrappers.EpisodeWrapper(fast, episode_length=6, action_repeat=2)
    state = env.reset(jax.random.key(0))
    goal = jnp.concatenate([state.info["goal"], jnp.zeros(4)])
    single = fast.step(state, goal)
    assert single.done == 1
    out = env.step(state, goal)
    assert out.done == 1 and out.reward == single.reward
    _assert_tree_equal(out.data, single.data)


def test_auto_reset_resets_only_done_worlds():
    inner = wrappers.BatchWrapper(
        wrappers.EpisodeWrapper(envs_mjx.make("point_reach", max_speed=100.0), 50), B
    )
    env = wrappers.AutoResetWrapper(inner)
    state = jax.jit(env.reset)(jax.random.key(3))
    finishing = np.array([True, False, True, False])
    # Worlds 0 and 2 jump onto their goals (success ends the episode); 1 and 3 stay put.
    target = jnp.where(finishing[:, None], state.info["goal"], state.data["pos"])
    action = jnp.concatenate([target, jnp.zeros((B, 4))], axis=-1)
    step = jax.jit(env.step)
    out = step(state, action)
    np.testing.assert_array_equal(out.done, finishing.astype(np.float32))

    own = (wrappers.RESET_RNG, wrappers.FINAL_OBS, wrappers.FINAL_METRICS)
    inner_info = {k: v for k, v in state.info.items() if k not in own}
    plain = jax.jit(inner.step)(state.replace(info=inner_info), action)
    for i in np.flatnonzero(~finishing):  # untouched worlds: what a plain step gives
        _assert_tree_close(_world(out.replace(info={}), i), _world(plain.replace(info={}), i))
        _assert_tree_close(_world({k: out.info[k] for k in plain.info}, i), _world(plain.info, i))
        _assert_tree_equal(out.info[wrappers.RESET_RNG][i], state.info[wrappers.RESET_RNG][i])
    episode_rng, next_rng = split_keys(state.info[wrappers.RESET_RNG], 1)
    fresh = jax.jit(inner.reset)(episode_rng)
    for i in np.flatnonzero(finishing):  # finished worlds: the new episode's first state
        _assert_tree_close(_world(out.data, i), _world(fresh.data, i))
        _assert_tree_close(_world(out.obs, i), _world(fresh.obs, i))
        _assert_tree_equal(out.info[wrappers.RESET_RNG][i], next_rng[i])
        assert out.info["steps"][i] == 0 and out.reward[i] == plain.reward[i]
        assert out.info[wrappers.FINAL_METRICS]["success"][i] == 1
        _assert_tree_close(_world(out.info[wrappers.FINAL_OBS], i), _world(plain.obs, i))
    _assert_tree_equal(step(state, action), out, "auto-reset is deterministic")


def test_batch_wrapper_matches_single_worlds():
    env = envs_mjx.make("point_reach")
    batched = wrappers.BatchWrapper(env)
    keys = jax.random.split(jax.random.key(0), B)
    state = batched.reset(keys)
    assert key_batch_shape(keys) == (B,) and state.done.shape == (B,)
    _assert_tree_equal(
        batched.reset(jax.random.key_data(keys)), state, "raw uint32 keys give the same worlds"
    )
    _assert_tree_equal(
        wrappers.BatchWrapper(env, B).reset(jax.random.key(0)).obs["proprio"],
        batched.reset(jax.random.split(jax.random.key(0), B)).obs["proprio"],
    )
    actions = _actions(batched)
    out = batched.step(state, actions)
    for i in range(B):
        single = env.step(env.reset(keys[i]), actions[i])
        np.testing.assert_allclose(out.obs["proprio"][i], single.obs["proprio"], rtol=1e-6)
    with pytest.raises(ValueError, match="batch_size"):
        batched.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"\[4, 7\]"):
        batched.step(state, jnp.zeros((B, 3)))
    with pytest.raises(ValueError, match=r"shape \[7\]"):
        env.step(env.reset(keys[0]), jnp.zeros(6))


def test_step_without_render_keeps_the_last_images():
    env = envs_mjx.make("point_reach_pixels")
    state = env.reset(jax.random.key(0))
    assert state.obs["rgb/front"].dtype == jnp.uint8 and state.obs["seg/wrist"].dtype == jnp.int32
    action = jnp.array([0.3, 0.3, 0.4, 0, 0, 0, 1])
    quiet = jax.jit(functools.partial(env.step, render=False))(state, action)
    assert not np.array_equal(quiet.obs["proprio"], state.obs["proprio"])
    np.testing.assert_array_equal(quiet.obs["depth/wrist"], state.obs["depth/wrist"])
    rendered = env.step(state, action)
    assert not np.array_equal(rendered.obs["depth/wrist"], state.obs["depth/wrist"])
    # The wrist camera looks straight down from the point: the table is `z` away at the centre.
    z = float(rendered.data["pos"][2])
    h, w = rendered.obs["depth/wrist"].shape
    np.testing.assert_allclose(rendered.obs["depth/wrist"][h // 2, w // 2], z, rtol=1e-5)


# ------------------------------------------------------------------------------ registry


def test_make_suggests_the_closest_name_and_field():
    with pytest.raises(KeyError, match="Did you mean 'point_reach'"):
        envs_mjx.make("point_reech")
    with pytest.raises(envs_mjx.UnknownEnvError, match="Did you mean 'success_radius'"):
        envs_mjx.make("point_reach", sucess_radius=0.1)
    assert envs_mjx.make("point_reach", success_radius=0.1).config.success_radius == 0.1


def test_all_tasks_is_a_live_view():
    assert {"point_reach", "point_reach_pixels", "mjx_boxes"} <= set(envs_mjx.ALL_TASKS)
    envs_mjx.register("_test_dummy", lambda: envs_mjx.make("point_reach"))
    try:
        assert "_test_dummy" in envs_mjx.ALL_TASKS and envs_mjx.ALL_TASKS[-1] == "_test_dummy"
        assert envs_mjx.make("_test_dummy").action_size == 7
        with pytest.raises(ValueError, match="already registered"):
            envs_mjx.register("_test_dummy", lambda: None)
    finally:
        registry._REGISTRY.pop("_test_dummy")
    assert "_test_dummy" not in envs_mjx.ALL_TASKS


def test_reset_data_is_kept_for_the_divergence_fallback():
    env = envs_mjx.make("mjx_boxes")
    spec = env.state_spec
    assert jax.tree.structure(spec.info[RESET_DATA]) == jax.tree.structure(spec.data)
    assert spec.data.time.dtype == jnp.float32 and not spec.data.time.weak_type


def test_mjx_env_takes_a_control_callable_and_splits_views():
    base = envs_mjx.make("mjx_boxes")
    seen = []

    def control(data, action):  # stands in for the arm's IK control_step: 7-DoF in, physics out
        seen.append(action.shape)
        return base.control(data, action[:2])

    with pytest.raises(ValueError, match="action_size"):
        envs_mjx.MjxEnv(base.mj_model, control=control)
    env = envs_mjx.MjxEnv(base.mj_model, mjx_model=base.model, control=control, action_size=7)
    assert env.model is base.model and env.action_size == 7
    out = jax.eval_shape(env.step, env.state_spec, jax.ShapeDtypeStruct((7,), jnp.float32))
    assert seen == [(7,)] and out.obs["proprio"].shape == (base.model.nq + base.model.nv,)
    stacked = {"rgb": jnp.zeros((2, 4, 5, 3), jnp.uint8), "K": jnp.ones((2, 3, 3))}
    views = split_views(stacked, ("front", "wrist"))
    assert sorted(views) == ["K/front", "K/wrist", "rgb/front", "rgb/wrist"]
    assert views["rgb/wrist"].shape == (4, 5, 3)
