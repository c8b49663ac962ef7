"""RLBench-like tasks: every task resets and steps through one compiled program, the success
predicates on hand-set states (positive and negative), colour variations, the keyframe experts
on a few seeds, and TPU lowering.

MJX compiles dominate: one env (small images) is batched over B worlds, two per task, and its
jitted `reset_task` and `step` serve every test that runs physics, the expert rollouts included.
The predicate tests build states on the host (`mujoco.mj_forward` + `mjx.put_data`) and compile
nothing heavy.
"""

import collections
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import envs_mjx
from envs_mjx import registry
from envs_mjx.tasks import rlbench, rlbench_expert
from vla3d_jax.eval.rollout import batched_reset_task
from vla3d_jax.testing import assert_lowers

PER_TASK = 2  # worlds per task in the shared batch
B = PER_TASK * len(rlbench.TASKS)
EXPERT_STEPS = 200  # every expert finishes well within this (slowest: the knife, ~125 steps)
TASK_IDS = jnp.repeat(jnp.arange(len(rlbench.TASKS), dtype=jnp.int32), PER_TASK)


@functools.cache
def _env():
    """The shared env: 2 small views, variations drawn from every colour. Its jitted, batched
    reset_task and step compile once for the whole file; `traces` counts step traces."""
    config = rlbench.RLBenchConfig(image_size=(24, 24), variation=None, variation_set="all")
    env = rlbench.RLBenchEnv(config)
    traces = collections.Counter()

    def step(state, action):
        traces["step"] += 1  # runs only while tracing
        return jax.vmap(env.step)(state, action)

    reset = batched_reset_task(env)  # what the evaluators compile
    return env, reset, jax.jit(step), traces


@pytest.fixture(scope="module")
def first_state():
    env, reset, _, _ = _env()
    return reset(jax.random.split(jax.random.key(0), B), TASK_IDS)


def _check_finite(state):
    for key, x in state.obs.items():
        x = np.asarray(x)
        if key.startswith("depth/"):  # +inf marks a ray that hit nothing; NaN never
            assert not np.isnan(x).any() and (x > 0).all(), key
        elif x.dtype.kind == "f":
            assert np.isfinite(x).all(), f"obs {key} is not finite"
    for key, x in {**state.metrics, "reward": state.reward, "done": state.done}.items():
        assert np.isfinite(np.asarray(x)).all(), f"{key} is not finite"


# ------------------------------------------------------------------------------ registry


def test_registered_names_and_configs():
    assert rlbench.RLBENCH_TASKS == (
        "rlbench/put_knife_on_chopping_board",
        "rlbench/take_umbrella_out_of_umbrella_stand",
        "rlbench/pick_up_cup",
        "rlbench/pick_up_cup_unseen",
    )
    for name in rlbench.RLBENCH_TASKS:
        assert name in envs_mjx.ALL_TASKS
        config = registry.default_config(name)
        assert isinstance(config, rlbench.RLBenchConfig) and config.task in rlbench.TASK_NAMES
    unseen = registry.default_config("rlbench/pick_up_cup_unseen")
    assert unseen.variation is None and unseen.variation_set == "unseen"
    env = envs_mjx.make("rlbench/pick_up_cup", variation=7)
    assert env.config.variation == 7 and env.num_variations("pick_up_cup") == 20
    assert env.instruction("pick_up_cup", 7) == "pick up the cyan cup"
    assert env.task("pick_up_cup").instruction == "pick up the cyan cup"  # fixed variation
    assert "{colour}" in rlbench.RLBenchEnv(unseen).task("pick_up_cup").instruction  # drawn
    with pytest.raises(ValueError, match="variations 0..0"):
        rlbench.instruction("take_umbrella_out_of_umbrella_stand", 3)
    assert (
        rlbench.instruction("put_knife_on_chopping_board") == "put the knife on the chopping board"
    )
    with pytest.raises(ValueError, match="out of range"):
        envs_mjx.make("rlbench/pick_up_cup", variation=20)
    with pytest.raises(ValueError, match="out of range"):
        envs_mjx.make("rlbench/put_knife_on_chopping_board", variation=1)
    with pytest.raises(ValueError, match="variation_set"):
        envs_mjx.make("rlbench/pick_up_cup", variation_set="held_out")


def test_palette_and_variation_splits():
    assert len(rlbench.PALETTE) >= 10 and len(set(rlbench.COLOUR_NAMES)) == len(rlbench.PALETTE)
    seen, unseen = set(rlbench.SEEN_VARIATIONS), set(rlbench.UNSEEN_VARIATIONS)
    assert not seen & unseen and seen | unseen == set(range(len(rlbench.PALETTE)))
    env = rlbench.RLBenchEnv(rlbench.RLBenchConfig(views=(), variation=None))
    keys = jax.random.split(jax.random.key(3), 64)
    variations = jnp.arange(64, dtype=jnp.int32) % len(rlbench.PALETTE)
    colours = jax.jit(jax.vmap(env._cup_colours, in_axes=(0, None, 0)))
    for task_id in range(len(rlbench.TASKS)):
        target, distractor = map(np.asarray, colours(keys, jnp.int32(task_id), variations))
        assert np.all(target != distractor)
        if task_id == rlbench.CUP:  # the variation's colour, the distractor from its split
            np.testing.assert_array_equal(target, variations)
            assert np.all((target >= 10) == (distractor >= 10))
        else:  # the other tasks never show an unseen colour
            assert set(target) | set(distractor) <= seen


# ------------------------------------------------------------------ reset / step, one compile


def test_every_task_resets_and_steps_in_one_program(first_state):
    env, _, step, traces = _env()
    state = first_state
    spec = env.observation_spec
    assert set(spec) == {"proprio"} | {
        f"{k}/{v}" for k in ("rgb", "depth", "seg", "K", "cam2world") for v in env.config.views
    }
    for key, s in spec.items():
        assert state.obs[key].shape == (B, *s.shape) and state.obs[key].dtype == s.dtype, key
    assert spec["rgb/front"].shape == (24, 24, 3)
    np.testing.assert_array_equal(state.info["task_id"], TASK_IDS)
    metric_keys = set(state.metrics)
    assert {f"success/{n}" for n in rlbench.TASK_NAMES} | {"success", "diverged"} <= metric_keys
    assert {
        "knife_on_board",
        "knife_released",
        "umbrella_out_of_stand",
        "cup_grasped",
    } <= metric_keys
    home = jnp.broadcast_to(jnp.asarray(env.home_action), (B, 7))
    for i in range(2):
        _check_finite(state)
        assert set(state.metrics) == metric_keys
        assert np.all(np.asarray(state.metrics["success"]) == 0), "no task starts solved"
        state = step(state, home + 0.02 * i)
    _check_finite(state)
    assert traces["step"] == 1, "one step program for every task"
    # The registered envs declare the same observations (at their own image size).
    for name in rlbench.RLBENCH_TASKS:
        other = envs_mjx.make(name, image_size=(24, 24))
        assert other.observation_size == env.observation_size, name


def test_reset_distribution(first_state):
    env, reset, _, _ = _env()
    scene = env.scene
    state = reset(jax.random.split(jax.random.key(1), B), TASK_IDS)
    for s in (first_state, state):
        qpos = np.asarray(s.data.qpos)
        for name in ("target_cup", "distractor_cup", "knife"):  # resting on the table
            np.testing.assert_allclose(qpos[:, scene.object_qpos_adr[name] + 2], 0.0, atol=1e-6)
        cups = [
            qpos[:, scene.object_qpos_adr[n] :][:, :2] for n in ("target_cup", "distractor_cup")
        ]
        assert np.all(np.linalg.norm(cups[0] - cups[1], axis=-1) > 0.15)
        sym = jax.vmap(env.symbolic_state)(s)
        for key, value in {"knife_on_board": 0, "umbrella_in_stand": 1, "cup_on_table": 1}.items():
            assert np.all(np.asarray(sym[key]) == value), key
        for task in rlbench.TASKS:  # every task's precondition holds at its reset
            assert np.all(task.precondition({k: np.asarray(v) for k, v in sym.items()}))
        # Colours: the cups wear their palette colours; variation is 0 outside pick_up_cup.
        palette = np.asarray([c for _, c in rlbench.PALETTE])
        rgba = np.asarray(s.info["geom_rgba"])
        wall = scene.geom_id("target_cup_wall0")
        np.testing.assert_allclose(rgba[:, wall, :3], palette[np.asarray(s.info["target_colour"])])
        variation = np.asarray(s.info["variation"])
        cup = np.asarray(TASK_IDS) == rlbench.CUP
        assert np.all(variation[~cup] == 0)
        np.testing.assert_array_equal(np.asarray(s.info["target_colour"])[cup], variation[cup])
    # Randomised: the two seeds give different layouts and board poses.
    assert not np.allclose(first_state.data.qpos, state.data.qpos)
    assert not np.allclose(first_state.data.mocap_pos, state.data.mocap_pos)


def _overlap(a, b) -> np.ndarray:
    """Whether rectangles a and b (x, y, yaw, half_x, half_y), [N, 5] each, overlap (SAT)."""
    corners = []
    for r in (a, b):
        c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
        ux, uy = np.stack([c, s], -1), np.stack([-s, c], -1)
        signs = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])
        offsets = signs[None, :, :1] * (r[:, None, 3:4] * ux[:, None])
        offsets = offsets + signs[None, :, 1:] * (r[:, None, 4:5] * uy[:, None])
        corners.append(r[:, None, :2] + offsets)  # [N, 4, 2]
    separated = np.zeros(len(a), bool)
    for r in (a, b):
        for axis in (np.stack([np.cos(r[:, 2]), np.sin(r[:, 2])], -1),
                     np.stack([-np.sin(r[:, 2]), np.cos(r[:, 2])], -1)):  # fmt: skip
            pa, pb = (np.einsum("nkd,nd->nk", k, axis) for k in corners)
            separated |= (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
    return ~separated


def test_reset_layout_footprints_never_overlap():
    env = rlbench.RLBenchEnv(rlbench.RLBenchConfig(views=()))
    layout = jax.jit(jax.vmap(env._layout))(jax.random.split(jax.random.key(4), 2048))
    layout = {k: np.asarray(v) for k, v in layout.items()}
    n = len(layout["knife"])

    def rect(name, half, shift=0.0):  # shift: the footprint's centre along the object's x axis
        x, y, yaw = layout[name].T
        return np.stack([x + shift * np.cos(yaw), y + shift * np.sin(yaw), yaw,
                         np.full(n, half[0]), np.full(n, half[1])], -1)  # fmt: skip

    cup = (0.035, 0.035)
    rects = {
        "target_cup": rect("target_cup", cup),
        "distractor_cup": rect("distractor_cup", cup),
        "knife": rect("knife", (0.12, 0.016), shift=0.07),  # handle end -0.05 to blade tip 0.19
        "chopping_board": rect("chopping_board", rlbench.BOARD_HALF[:2]),
        "umbrella_stand": rect("umbrella_stand", (rlbench.STAND_HALF, rlbench.STAND_HALF)),
    }
    names = list(rects)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not np.any(_overlap(rects[a], rects[b])), (a, b)
    # The test can fail: a knife moved onto the board overlaps it.
    onto = rects["chopping_board"].copy()
    onto[:, 3:] = (0.12, 0.016)
    assert np.all(_overlap(onto, rects["chopping_board"]))
    # The umbrella's tip lies inside its stand.
    tip = layout["umbrella_pos"][:, :2] - layout["umbrella_stand"][:, :2]
    assert np.all(np.abs(tip) < rlbench.STAND_HALF - 0.01)


# ----------------------------------------------------------------------------- predicates


def _host_data(env, qpos, mocap_pos=None, fingers=None):
    """mjx.Data from a hand-set state, forward-propagated on the host (contacts included)."""
    scene = env.scene
    m = scene.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    if fingers is not None:
        d.qpos[scene.finger_qpos_adr] = fingers
    if mocap_pos is not None:
        d.mocap_pos[:] = mocap_pos
    mujoco.mj_forward(m, d)
    return mjx.put_data(m, d, impl="jax")


def _evaluate(env, data, start, task):
    info = {"task_id": jnp.int32(env.task_id(task))}
    info["start"] = env.snapshot(start, info)
    terms = {k: float(v) for k, v in env.terms(data, info).items()}
    success = {k: bool(v) for k, v in env.task_success(data, info).items()}
    return terms, success


def _set_pose(qpos, adr, xyz, yaw=0.0, quat=None):
    qpos = qpos.copy()
    qpos[adr : adr + 3] = xyz
    qpos[adr + 3 : adr + 7] = quat if quat is not None else (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
    return qpos


@pytest.fixture(scope="module")
def nominal():
    """(env, home qpos with the authored object poses, default mocap poses, ee position)."""
    env = rlbench.RLBenchEnv(rlbench.RLBenchConfig(views=()))
    m = env.scene.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    return env, d.qpos.copy(), d.mocap_pos.copy(), d.site_xpos[env.scene.ee_site].copy()


def test_knife_predicate(nominal):
    env, qpos, mocap, ee = nominal
    scene, task = env.scene, "put_knife_on_chopping_board"
    adr, board = scene.object_qpos_adr["knife"], scene.mocap_ids["chopping_board"]
    start = _host_data(env, qpos)
    top = 2 * rlbench.BOARD_HALF[2]
    centre = mocap[board] + [0, 0, top]
    mid = rlbench.KNIFE_AXIS[1]
    for yaw in (0.0, np.pi):  # either way round
        on = _set_pose(qpos, adr, centre - mid * np.array([np.cos(yaw), np.sin(yaw), 0]), yaw)
        terms, success = _evaluate(env, _host_data(env, on), start, task)
        assert terms["knife_on_board"] == 1 and terms["knife_released"] == 1 and success[task]
    # On the table beside the board; half over its end; across it.
    off = {
        "table": _set_pose(qpos, adr, centre - [0.0, 0.25, top]),
        "overhang": _set_pose(qpos, adr, centre + [0.1, 0.0, 0.0]),
        "across": _set_pose(qpos, adr, centre - [0.0, mid, 0.0], np.pi / 2),
    }
    for why, q in off.items():
        terms, success = _evaluate(env, _host_data(env, q), start, task)
        assert terms["knife_on_board"] == 0 and not success[task], why
    # Held in the closed gripper just above a board placed under it: on the board, but grasped.
    grip = ee - [rlbench.KNIFE_GRASP_X, 0.0, 0.013]
    held = _set_pose(qpos, adr, grip)
    mocap_held = mocap.copy()
    mocap_held[board] = grip + [mid, 0.0, -top]
    closed = _host_data(env, held, mocap_held, fingers=[0.011, 0.011])
    terms, success = _evaluate(env, closed, start, task)
    assert terms["knife_on_board"] == 1 and terms["knife_released"] == 0 and not success[task]
    opened = _host_data(env, held, mocap_held, fingers=[0.04, 0.04])
    terms, success = _evaluate(env, opened, start, task)
    assert terms["knife_released"] == 1 and success[task]


def test_umbrella_predicate(nominal):
    env, qpos, mocap, _ = nominal
    scene, task = env.scene, "take_umbrella_out_of_umbrella_stand"
    adr = scene.object_qpos_adr["umbrella"]
    stand = mocap[scene.mocap_ids["umbrella_stand"]]
    start = _host_data(env, qpos)
    lying = (np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4), 0.0)  # axis along world x
    cases = {
        "in the stand": (_set_pose(qpos, adr, stand), False),
        "raised 10 cm": (_set_pose(qpos, adr, stand + [0, 0, 0.1]), False),
        "raised 17 cm": (_set_pose(qpos, adr, stand + [0, 0, 0.17]), True),
        "on the table": (_set_pose(qpos, adr, [0.25, -0.05, 0.02], quat=lying), True),
    }
    for why, (q, out) in cases.items():
        terms, success = _evaluate(env, _host_data(env, q), start, task)
        assert terms["umbrella_out_of_stand"] == float(out) and success[task] == out, why
        assert int(env.symbolic(_host_data(env, q), {})["umbrella_in_stand"]) == int(not out), why


def test_cup_predicate(nominal):
    env, qpos, _, ee = nominal
    scene, task = env.scene, "pick_up_cup"
    target, other = (scene.object_qpos_adr[n] for n in ("target_cup", "distractor_cup"))
    # A cup whose +y wall sits between the home pads, its base 5.5 cm below the ee point.
    in_hand = ee - [0.0, rlbench.CUP_WALL_OFFSET, rlbench_expert.CUP_GRASP_Z]
    lifted = _set_pose(qpos, target, in_hand)
    start = _host_data(env, qpos)  # the cup on the table, far below
    closed = [0.004, 0.004]  # pads squeeze the 1 cm wall
    terms, success = _evaluate(env, _host_data(env, lifted, fingers=closed), start, task)
    assert terms["cup_left_pad"] == terms["cup_right_pad"] == 1
    assert terms["cup_grasped"] == 1 and terms["cup_out_of_start"] == 1 and success[task]
    assert terms["cup_lift"] > 0.3 and terms["distractor_grasped"] == 0
    # Fingers open: lifted but not grasped.
    terms, success = _evaluate(env, _host_data(env, lifted, fingers=[0.04, 0.04]), start, task)
    assert terms["cup_grasped"] == 0 and terms["cup_out_of_start"] == 1 and not success[task]
    # Grasped but raised only 3 cm above where it started: still inside its start volume.
    low_start = _host_data(env, _set_pose(qpos, target, in_hand - [0, 0, 0.03]))
    terms, success = _evaluate(env, _host_data(env, lifted, fingers=closed), low_start, task)
    assert terms["cup_grasped"] == 1 and terms["cup_out_of_start"] == 0 and not success[task]
    # The distractor in the hand instead: the wrong cup.
    wrong = _set_pose(qpos, other, in_hand)
    terms, success = _evaluate(env, _host_data(env, wrong, fingers=closed), start, task)
    assert terms["distractor_grasped"] == 1 and terms["cup_grasped"] == 0 and not success[task]
    # At rest on the table: nothing.
    terms, success = _evaluate(env, start, start, task)
    assert terms["cup_out_of_start"] == 0 and not any(success.values())


# -------------------------------------------------------------------------------- experts


def test_experts_solve_every_task(first_state):
    # A Python loop over the shared step program (a `experts.rollout` would compile its own).
    env, _, step, traces = _env()
    expert = rlbench_expert.rlbench_expert(env)
    act = jax.jit(jax.vmap(expert.act))
    state = first_state
    es = jax.jit(jax.vmap(expert.init))(state)
    first = np.full(B, -1)
    for t in range(EXPERT_STEPS):
        action, es = act(state, es)
        state = step(state, action)
        hit = np.asarray(state.metrics["success"]) > 0
        first = np.where((first < 0) & hit, t + 1, first)
        if np.all(first > 0):
            break
    assert np.all(first > 0), f"expert failed in worlds {np.flatnonzero(first < 0)} ({TASK_IDS})"
    assert np.all(np.asarray(state.metrics["diverged"]) == 0)
    assert traces["step"] == 1


# ------------------------------------------------------------------------------- lowering


def test_reset_and_step_lower_for_tpu():
    env = _env()[0]
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    task_id = jax.ShapeDtypeStruct((), jnp.int32)
    assert_lowers(env.reset_task, key, task_id, platforms=("tpu",))
    action = jax.ShapeDtypeStruct((7,), jnp.float32)
    assert_lowers(env.step, env.state_spec, action, platforms=("tpu",))
    expert = rlbench_expert.rlbench_expert(env)
    expert_state = jax.eval_shape(expert.init, env.state_spec)
    assert_lowers(expert.act, env.state_spec, expert_state, platforms=("tpu",))
