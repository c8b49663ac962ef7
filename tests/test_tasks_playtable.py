"""CALVIN-like playtable tasks: every task resets and steps through one compiled program (the
task id is traced), the success predicates on hand-set states (positive and negative), the LED
and light toggles, the symbolic state and chain sampling, the scripted experts on a few seeds and
a second subtask switched to without a reset, and TPU lowering.

MJX compiles dominate: one env (tiny images) is batched over one world per task; its jitted
`reset_task` and `step` (and the expert's `act`) serve every test that runs physics. Predicate
tests build states on the host (`mujoco.mj_forward` + `mjx.put_data`) and jit only `metrics`.
"""

import collections
import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs_mjx
from envs_mjx import experts
from envs_mjx.control import ee_action
from envs_mjx.env import RESET_DATA
from envs_mjx.tasks import base
from envs_mjx.tasks import playtable as pt
from vla3d_jax.eval.rollout import batched_reset_task
from vla3d_jax.testing import assert_lowers

T = len(pt.PLAYTABLE_TASKS)
B = T  # one world per task in the shared batch
TASK_IDS = jnp.arange(T, dtype=jnp.int32)
EXPERT_STEPS = 200  # the slowest expert (place) succeeds by ~150 steps


@functools.cache
def _env():
    """The shared env (2 views of 8x8 pixels) with its jitted batched reset_task, step and
    expert act; `traces` counts how often the step was traced."""
    env = pt.PlaytableEnv(pt.PlaytableConfig(image_size=(8, 8)))
    expert = experts.playtable_expert(env)
    traces = collections.Counter()

    def step(state, action):
        traces["step"] += 1  # runs only while tracing
        return jax.vmap(env.step)(state, action)

    reset = batched_reset_task(env)  # what the evaluators compile
    act = jax.jit(jax.vmap(expert.act))
    init = jax.jit(jax.vmap(expert.init))
    return env, reset, jax.jit(step), act, init, traces


@functools.cache
def _first_state():
    env, reset, *_ = _env()
    return reset(jax.random.split(jax.random.key(0), B), TASK_IDS)


def _world(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def _host_sym(env, state):
    sym = jax.vmap(env.symbolic_state)(state)
    return [{k: int(v[i]) for k, v in sym.items()} for i in range(B)]


def _hold(env, state):
    """Actions that hold each world's current ee pose."""
    return jax.vmap(lambda d: ee_action(env.scene, d))(state.data)


# ---------------------------------------------------------------------------------- tasks


def test_task_table_and_registry():
    names = pt.PLAYTABLE_TASK_NAMES
    assert len(names) >= 20 and len(set(names)) == len(names)
    assert {t.category for t in pt.PLAYTABLE_TASKS} == {
        "drawer",
        "slider",
        "lightbulb",
        "led",
        "lift",
        "push",
        "rotate",
        "place",
        "stack",
    }
    for task in pt.PLAYTABLE_TASKS:
        assert task.instruction and task.instruction == task.instruction.strip()
        assert f"calvin/{task.name}" in envs_mjx.ALL_TASKS
    env = envs_mjx.make("calvin/rotate_red_block_left", views=())
    assert env.config.task == "rotate_red_block_left" and env.camera is None
    assert env.task_names == names
    with pytest.raises(ValueError, match="unknown task"):
        pt.PlaytableEnv(pt.PlaytableConfig(task="open_the_fridge"))
    with pytest.raises(ValueError, match="unknown views"):
        pt.PlaytableEnv(pt.PlaytableConfig(views=("top",)))


def test_every_task_resets_and_steps_in_one_program():
    env, _, step, _, _, traces = _env()
    state = _first_state()
    spec = env.observation_spec
    assert spec["proprio"].shape == (base.PROPRIO_SIZE,)
    assert spec["rgb/front"].shape == (8, 8, 3) and spec["depth/wrist"].shape == (8, 8)
    np.testing.assert_array_equal(state.info["task_id"], TASK_IDS)
    # Each world starts where its task's preconditions hold, not yet solved.
    for i, sym in enumerate(_host_sym(env, state)):
        task = env.tasks[i]
        assert task.precondition(sym), (task.name, sym)
    assert not np.asarray(state.metrics["success"]).any()
    keys = set(state.metrics)
    assert {f"success/{n}" for n in env.task_names} | {"success", "diverged"} <= keys
    for i in range(3):
        for key, x in state.obs.items():
            assert x.shape == (B, *spec[key].shape) and x.dtype == spec[key].dtype, key
            x = np.asarray(x)
            if key.startswith("depth/"):
                assert not np.isnan(x).any() and (x > 0).all(), key
            elif x.dtype.kind == "f":
                assert np.isfinite(x).all(), key
        weak = [
            jax.tree_util.keystr(p)
            for p, x in jax.tree_util.tree_leaves_with_path(state)
            if getattr(x, "weak_type", False)
        ]
        assert not weak, weak
        assert set(state.metrics) == keys
        assert all(np.isfinite(np.asarray(v)).all() for v in state.metrics.values())
        if i < 2:
            state = step(state, _hold(env, state))
    assert not np.asarray(state.metrics["diverged"]).any()
    np.testing.assert_array_equal(state.info["task_steps"], 2)
    assert traces["step"] == 1  # every task, reset and stepped states: one trace


def test_reset_is_seeded_and_randomised():
    env, reset, *_ = _env()
    keys = jax.random.split(jax.random.key(0), B)
    a, b = _first_state(), reset(keys, TASK_IDS)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)  # same seed, same episode
    c = reset(jax.random.split(jax.random.key(1), B), TASK_IDS)
    blocks = np.concatenate([env.block_adr + k for k in range(3)])
    moved = np.asarray(a.data.qpos)[:, blocks] - np.asarray(c.data.qpos)[:, blocks]
    assert np.abs(moved).max() > 1e-3
    rgba = np.asarray(a.info["geom_rgba"])
    red = env.scene.geom_id("red_block")
    assert len({tuple(x) for x in rgba[:, red, :3]}) > 1  # colours drawn from the palette
    palette = np.asarray(pt.PALETTES["red_block"])
    assert all(np.isclose(palette, x).all(-1).any() for x in rgba[:, red, :3])
    assert np.abs(np.asarray(a.info["camera_jitter"]) - np.eye(4)).max() > 0


# ------------------------------------------------------------------------------ predicates


def _metrics_fn():
    env = _env()[0]
    return env, jax.jit(env.metrics)


def _set_state(env, world, edit, info=None):
    """Metrics of world `world`'s reset state with `edit(qpos)` applied (host forward)."""
    state = _world(_first_state(), world)
    qpos = np.array(state.data.qpos, np.float64)
    edit(qpos)
    m = env.scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    data = mjx.put_data(m, d, impl="jax")
    info = {k: v for k, v in state.info.items() if k != RESET_DATA} | (info or {})
    return data, info


def _yaw(qpos, adr, angle, tilt=0.0):
    q = np.zeros(4)
    r = np.zeros(4)
    mujoco.mju_axisAngle2Quat(q, np.array([0.0, 0.0, 1.0]), angle)
    mujoco.mju_axisAngle2Quat(r, np.array([1.0, 0.0, 0.0]), tilt)
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, q, qpos[adr + 3 : adr + 7].copy())
    mujoco.mju_mulQuat(out, r, out.copy())
    qpos[adr + 3 : adr + 7] = out


def _success(env, metrics, name):
    return bool(metrics[f"success/{name}"])


def test_fixture_predicates():
    env, metrics = _metrics_fn()
    adr = env.fixture_adr
    tid = env.task_id

    def drawer_by(dq):
        return lambda q: q.__setitem__(adr["drawer"], q[adr["drawer"]] + dq)

    out = metrics(*_set_state(env, tid("open_drawer"), drawer_by(0.15)))
    assert _success(env, out, "open_drawer") and not _success(env, out, "close_drawer")
    assert float(out["success"]) == 1.0  # the world's own task
    out = metrics(*_set_state(env, tid("open_drawer"), drawer_by(0.1)))
    assert not _success(env, out, "open_drawer")  # under the 0.12 m threshold
    out = metrics(*_set_state(env, tid("close_drawer"), drawer_by(-0.15)))
    assert _success(env, out, "close_drawer")

    def slider_to(y):
        return lambda q: q.__setitem__(adr["slider"], y)

    out = metrics(*_set_state(env, tid("move_slider_left"), slider_to(0.13)))
    assert _success(env, out, "move_slider_left") and not _success(env, out, "move_slider_right")
    out = metrics(*_set_state(env, tid("move_slider_left"), slider_to(-0.05)))
    assert not _success(env, out, "move_slider_left")  # 0.1 m < 0.15 m
    out = metrics(*_set_state(env, tid("move_slider_right"), slider_to(-0.13)))
    assert _success(env, out, "move_slider_right")

    # Lights: success is a change of the flag since the start, either way.
    data, info = _set_state(env, tid("turn_on_led"), lambda q: None)
    assert not bool(info["led_on"])
    assert _success(env, metrics(data, info | {"led_on": jnp.array(True)}), "turn_on_led")
    assert not _success(env, metrics(data, info), "turn_on_led")
    data, info = _set_state(env, tid("turn_off_lightbulb"), lambda q: None)
    out = metrics(data, info | {"lightbulb_on": jnp.array(False)})
    assert _success(env, out, "turn_off_lightbulb") and not _success(env, out, "turn_on_lightbulb")


def test_button_toggles_led_and_switch_sets_light():
    env = _env()[0]
    state = _world(_first_state(), env.task_id("turn_on_led"))
    info = {k: v for k, v in state.info.items() if k != RESET_DATA}
    data = state.data
    b, s = env.fixture_adr["button"], env.fixture_adr["switch"]

    def with_q(adr, value):
        return data.replace(qpos=data.qpos.at[adr].set(value))

    update = jax.jit(env.update_info)
    led = [bool(info["led_on"])]
    for q in (-0.013, -0.014, -0.001, -0.013):  # press, hold, release, press
        info = update(data, with_q(b, q), info)
        led.append(bool(info["led_on"]))
    assert led == [False, True, True, True, False]  # one toggle per press
    light = []
    for q in (0.3, 0.1, -0.1, -0.3, 0.1):
        info = update(data, with_q(s, q), info)
        light.append(bool(info["lightbulb_on"]))
    assert light == [True, True, True, False, False]  # hysteresis between -0.2 and 0.2
    # The LED and the bulb render in their state's colour.
    rgba = np.asarray(env.geom_rgba(data, info | {"led_on": jnp.array(True)}))
    np.testing.assert_allclose(rgba[env.led_geom], pt.LED_RGBA[pt.ON])
    rgba = np.asarray(env.geom_rgba(data, info))
    np.testing.assert_allclose(rgba[env.led_geom], pt.LED_RGBA[pt.OFF])
    np.testing.assert_allclose(rgba[env.lightbulb_geom], pt.LIGHTBULB_RGBA[pt.OFF])


def test_block_predicates():
    env, metrics = _metrics_fn()
    tid = env.task_id
    red, blue = env.block_adr[0], env.block_adr[1]

    def rotate(angle, tilt=0.0):
        return lambda q: _yaw(q, red, angle, tilt)

    out = metrics(*_set_state(env, tid("rotate_red_block_left"), rotate(math.radians(90))))
    assert _success(env, out, "rotate_red_block_left")
    assert not _success(env, out, "rotate_red_block_right")
    out = metrics(*_set_state(env, tid("rotate_red_block_right"), rotate(math.radians(-75))))
    assert _success(env, out, "rotate_red_block_right")
    out = metrics(*_set_state(env, tid("rotate_red_block_left"), rotate(math.radians(45))))
    assert not _success(env, out, "rotate_red_block_left")  # under 60 degrees
    tilted = rotate(math.radians(90), tilt=math.radians(45))
    out = metrics(*_set_state(env, tid("rotate_red_block_left"), tilted))
    assert not _success(env, out, "rotate_red_block_left")  # tipped over, not rotated

    def raise_red(q):
        q[red + 2] += 0.1

    data, info = _set_state(env, tid("lift_red_block_table"), raise_red)
    out = metrics(data, info)
    assert not _success(env, out, "lift_red_block_table")  # high, but nothing holds it
    assert int(env.block_locations(data)[0]) == pt.OTHER

    def push_blue(dy, dz=0.0):
        def edit(q):
            q[blue + 1] += dy
            q[blue + 2] += dz

        return edit

    out = metrics(*_set_state(env, tid("push_blue_block_left"), push_blue(0.12)))
    assert _success(env, out, "push_blue_block_left")
    assert not _success(env, out, "push_blue_block_right")
    out = metrics(*_set_state(env, tid("push_blue_block_left"), push_blue(0.12, 0.06)))
    assert not _success(env, out, "push_blue_block_left")  # carried, not pushed
    out = metrics(*_set_state(env, tid("push_blue_block_right"), push_blue(-0.05)))
    assert not _success(env, out, "push_blue_block_right")  # 5 cm < 10 cm


def test_place_stack_unstack_predicates_and_symbolic_state():
    env, metrics = _metrics_fn()
    tid = env.task_id
    first = _first_state()
    half = env.block_half

    def move(i, x, y, z):
        adr = env.block_adr[i]
        return lambda q: q.__setitem__(slice(adr, adr + 3), (x, y, z))

    # Into the open drawer.
    w = tid("place_in_drawer")
    i = int(pt.carried_block(_host_sym(env, first)[w]))
    drawer_q = float(first.data.qpos[w, env.fixture_adr["drawer"]])
    x = env.drawer_body0[0] - drawer_q + pt.DRAWER_BLOCK_OFFSET
    data, info = _set_state(env, w, move(i, x, -0.44, env.drawer_floor_z + half[i, 2] - 1e-4))
    out = metrics(data, info)
    assert _success(env, out, "place_in_drawer") and not _success(env, out, "place_in_slider")
    assert int(env.block_locations(data)[i]) == pt.DRAWER

    # Into the cabinet compartment.
    w = tid("place_in_slider")
    i = int(pt.carried_block(_host_sym(env, first)[w]))
    data, info = _set_state(env, w, move(i, 0.66, 0.0, half[i, 2] - 1e-4))
    assert _success(env, metrics(data, info), "place_in_slider")
    assert int(env.block_locations(data)[i]) == pt.SLIDER

    # Onto another block.
    w = tid("stack_block")
    sym = _host_sym(env, first)[w]
    i, j = int(pt.carried_block(sym)), int(pt.base_block(sym))
    xy = np.asarray(first.data.qpos[w, env.block_adr[j] : env.block_adr[j] + 2])
    top = 2 * half[j, 2] + half[i, 2] - 3e-4
    data, info = _set_state(env, w, move(i, xy[0], xy[1], top))
    assert _success(env, metrics(data, info), "stack_block")
    assert int(env.block_locations(data)[i]) == pt.STACKED

    # Off its base, back on the table (and a block left on its base is not unstacked).
    w = tid("unstack_block")
    sym = _host_sym(env, first)[w]
    i = [k for k, b in enumerate(pt.BLOCKS) if sym[b] == pt.STACKED][0]
    assert not _success(env, metrics(*_set_state(env, w, lambda q: None)), "unstack_block")
    data, info = _set_state(env, w, move(i, 0.25, 0.45, half[i, 2] - 1e-4))  # no slot there
    out = metrics(data, info)
    assert _success(env, out, "unstack_block") and not _success(env, out, "stack_block")
    assert int(env.block_locations(data)[i]) == pt.TABLE


def test_chain_sampling_respects_preconditions_and_categories():
    rng = np.random.default_rng(0)
    env = _env()[0]
    for sym in _host_sym(env, _first_state())[:8]:
        chain = base.sample_chain(pt.PLAYTABLE_TASKS, sym, rng, length=5)
        assert chain is not None and len(chain) == 5
        cats = [pt.PLAYTABLE_TASKS[i].category for i in chain]
        assert len(set(cats)) == 5
        state = dict(sym)
        for i in chain:
            assert pt.PLAYTABLE_TASKS[i].precondition(state)
            state = {k: int(v) for k, v in pt.PLAYTABLE_TASKS[i].apply_effects(state).items()}
    grasped = {**sym, "red_block": pt.GRASPED}
    lift = pt.PLAYTABLE_TASKS[pt.PLAYTABLE_TASK_NAMES.index("lift_blue_block_table")]
    assert not lift.precondition(grasped)  # the hand is full
    place = pt.PLAYTABLE_TASKS[pt.PLAYTABLE_TASK_NAMES.index("place_in_slider")]
    assert int(place.apply_effects(grasped)["red_block"]) == pt.SLIDER


# --------------------------------------------------------------------------------- experts


def _run_expert(state, steps=EXPERT_STEPS):
    env, _, step, act, init, _ = _env()
    es = init(state)
    first = np.full(B, -1)
    for k in range(steps):
        action, es = act(state, es)
        state = step(state, action)
        hit = np.asarray(state.metrics["success"]) > 0
        first = np.where((first < 0) & hit, k + 1, first)
        if (first >= 0).all():
            break
    return state, first


@pytest.mark.parametrize("seed", [1, 2])
def test_experts_solve_every_task_then_a_second_subtask(seed):
    env, reset, *_ = _env()
    state = reset(jax.random.split(jax.random.key(seed), B), TASK_IDS)
    state, first = _run_expert(state)
    failed = [env.task_names[i] for i in np.flatnonzero(first < 0)]
    assert not failed, f"experts failed on {failed} (seed {seed})"
    # CALVIN-style: a next subtask on the same world, no reset. Pick for each world a task whose
    # precondition holds now and whose category differs.
    rng = np.random.default_rng(seed)
    nxt = []
    for i, sym in enumerate(_host_sym(env, state)):
        ok = [
            k
            for k, t in enumerate(env.tasks)
            if t.precondition(sym) and t.category != env.tasks[i].category
        ]
        nxt.append(int(rng.choice(ok)))
    state = jax.jit(jax.vmap(env.set_task))(state, jnp.asarray(nxt, jnp.int32))
    np.testing.assert_array_equal(state.info["task_steps"], 0)
    assert not np.asarray(state.metrics["success"]).any()  # measured from the new start
    state, first = _run_expert(state)
    failed = [(env.task_names[i], env.task_names[nxt[i]]) for i in np.flatnonzero(first < 0)]
    assert not failed, f"second subtasks failed: {failed} (seed {seed})"


# -------------------------------------------------------------------------------- lowering


def test_reset_and_step_lower_for_tpu():
    env = _env()[0]
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    task = jax.ShapeDtypeStruct((), jnp.int32)
    assert_lowers(env.reset_task, key, task)
    action = jax.ShapeDtypeStruct((env.action_size,), jnp.float32)
    spec = jax.eval_shape(env.reset_task, jax.random.key(0), jnp.int32(0))
    assert_lowers(env.step, spec, action)
