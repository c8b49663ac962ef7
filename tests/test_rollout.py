"""The rollout engine on the trivial `point_reach` env (no physics compile): dense and keyframe
execution, rendering only where the policy observes, chains of subtasks with per-world switching
and stop-at-first-failure, call budgets, chunked == unchunked, clear errors, TPU lowering, and the
behaviour-cloning baseline trained on oracle demonstrations.

The oracles here read their goal from the instruction (the engine passes each world's instruction
index and tokens) or from the observation, never from the env state.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from envs_mjx.trivial import PointReach, PointReachConfig
from vla3d_jax import sharding
from vla3d_jax.data.schema import Episode
from vla3d_jax.eval import baselines
from vla3d_jax.eval import rollout as ro
from vla3d_jax.testing import assert_lowers

B = 6
GOALS = np.array([[0.2, 0.1, 0.2], [-0.2, -0.1, 0.1], [0.0, 0.0, 0.9]], np.float32)  # 2: z > 0.4
TEXTS = ("go to a", "go to b", "go to the ceiling")
ENV = PointReach(PointReachConfig())
PIX = PointReach(PointReachConfig(views=("front",), image_size=(16, 16)))
reset = jax.jit(jax.vmap(ENV.reset))
reset_pix = jax.jit(jax.vmap(PIX.reset))


def _keys(n=B, seed=0):
    return jax.random.split(jax.random.key(seed), n)


def _goal_oracle(mode="dense", k=4, images=False, privileged=False):
    """Heads for obs["goal"] (K copies), keeping the current orientation, gripper open."""

    def init(params, inp, rng):
        return {"calls": jnp.zeros(inp.new_task.shape, jnp.int32)}

    def act(params, state, inp, rng):
        goal, cur = inp.obs["goal"], inp.obs["proprio"]
        action = jnp.concatenate([goal, cur[:, 3:6], jnp.ones_like(goal[:, :1])], -1)
        return jnp.repeat(action[:, None], k, 1), {"calls": state["calls"] + inp.acting}

    return ro.Policy(init, act, k, mode, images=images, privileged=privileged, name="oracle")


def _instruction_oracle(k=2):
    """Heads for GOALS[instruction index]; checks that the tokens match that index."""
    table = jnp.asarray(ro.byte_tokens(TEXTS))

    def init(params, inp, rng):
        return {"bad_tokens": jnp.zeros(inp.new_task.shape, bool)}

    def act(params, state, inp, rng):
        goal = jnp.asarray(GOALS)[inp.instruction_index]
        cur = inp.obs["proprio"]
        action = jnp.concatenate([goal, cur[:, 3:6], jnp.ones_like(goal[:, :1])], -1)
        bad = jnp.any(inp.instruction != table[inp.instruction_index], -1)
        return jnp.repeat(action[:, None], k, 1), {"bad_tokens": state["bad_tokens"] | bad}

    return ro.Policy(init, act, k, "dense", images=False, name="instruction_oracle")


def _switch(state, task):
    """A next subtask of point_reach: a new goal (GOALS[task]) in info and obs."""
    goal = jnp.asarray(GOALS)[task]
    info = {**state.info, "goal": goal, "task_id": task}
    return state.replace(info=info, obs={**state.obs, "goal": goal})


def _with_task(state, tasks):
    """Batched reset states with task ids [B] and their goals."""
    return jax.vmap(_switch)(state, jnp.asarray(tasks, jnp.int32))


def _run(engine, state, tasks=None, keys=None, record=False, params=None):
    batch = state.done.shape[0]
    tasks = jnp.zeros((batch, 1), jnp.int32) if tasks is None else jnp.asarray(tasks, jnp.int32)
    keys = _keys(batch) if keys is None else keys
    return jax.device_get(engine.run(params, state, tasks, keys, jnp.bool_(record)))


# ------------------------------------------------------------------------------ execution


def test_dense_replans_every_k_steps_and_keyframes_move_at_capped_speed():
    cfg = ro.RolloutConfig(max_steps=80)
    dense = _run(ro.Engine(ENV, _goal_oracle("dense", 4), cfg, TEXTS[:1]), reset(_keys()))
    first = dense["first"][:, 0]
    assert dense["success"].all() and (first > 0).all()
    np.testing.assert_array_equal(dense["calls"], np.ceil(first / 4))
    np.testing.assert_array_equal(dense["policy_state"]["calls"], dense["calls"])
    assert int(dense["steps"]) == first.max()  # the loop ends with the last world

    kf = ro.KeyframeConfig(max_speed=0.2)
    slow = ro.Engine(ENV, _goal_oracle("keyframe", 2), ro.RolloutConfig(max_steps=120, keyframe=kf),
                     TEXTS[:1])  # fmt: skip
    state = reset(_keys())
    dist = np.linalg.norm(np.asarray(state.obs["proprio"][:, :3] - state.info["goal"]), axis=-1)
    out = _run(slow, state)  # donates `state`
    assert out["success"].all()
    np.testing.assert_array_equal(out["calls"], 1)  # success inside the first keyframe
    # The command moves 0.2 m/s * 1/30 s per step, so reaching the 3 cm ball takes at least:
    least = np.floor((dist - ENV.config.success_radius) / (0.2 / 30))
    assert (out["first"][:, 0] >= least).all() and (out["first"][:, 0] < least + 8).all()


def test_gripper_keyframes_settle_and_call_budget_ends_episodes():
    g = 5

    def toggle_gripper(params, state, inp, rng):  # hold the pose, flip the gripper each call
        cur = inp.obs["proprio"]
        grip = 1.0 - jnp.round(cur[:, 6:])
        return jnp.concatenate([cur[:, :6], grip], -1)[:, None], state

    policy = ro.Policy(lambda p, i, r: {}, toggle_gripper, 1, "keyframe", images=False)
    kf = ro.KeyframeConfig(gripper_steps=g)
    cfg = ro.RolloutConfig(max_steps=40, keyframe=kf)
    out = _run(ro.Engine(ENV, policy, cfg, TEXTS[:1]), reset(_keys()))
    assert not out["success"].any()
    np.testing.assert_array_equal(out["calls"], math.ceil(40 / (g + 1)))

    budget = ro.RolloutConfig(max_steps=40, max_calls=2, keyframe=kf)
    out = _run(ro.Engine(ENV, policy, budget, TEXTS[:1]), reset(_keys()))
    np.testing.assert_array_equal(out["calls"], 2)
    assert not out["success"].any() and int(out["steps"]) == 2 * (g + 1)  # stopped, not 40


def test_images_are_rendered_only_when_a_policy_observes():
    first_images = np.asarray(reset_pix(_keys()).obs["rgb/front"])
    cfg = ro.RolloutConfig(max_steps=40)
    blind = _run(ro.Engine(PIX, _goal_oracle("dense", 4), cfg, TEXTS[:1]), reset_pix(_keys()))
    assert int(blind["renders"]) == 0

    render = ro.batch_renderer(PIX)

    def check_fresh(params, s, inp, rng):  # privileged only to re-render the true state
        now = render(inp.state)["rgb/front"]
        stale = inp.acting & jnp.any(now != inp.obs["rgb/front"], axis=(1, 2, 3))
        goal, cur = inp.obs["goal"], inp.obs["proprio"]
        action = jnp.concatenate([goal, cur[:, 3:6], jnp.ones_like(goal[:, :1])], -1)
        return jnp.repeat(action[:, None], 4, 1), {"stale": s["stale"] | stale}

    policy = ro.Policy(lambda p, i, r: {"stale": jnp.zeros(B, bool)}, check_fresh, 4, "dense",
                       images=True, privileged=True)  # fmt: skip
    out = _run(ro.Engine(PIX, policy, cfg, TEXTS[:1]), reset_pix(_keys()))
    assert out["success"].all() and not out["policy_state"]["stale"].any()
    # One render after each step at which some world will re-plan (every 4th, until the last).
    last = int(out["first"].max())
    assert int(out["renders"]) == len(range(4, last, 4))

    # Recording adds renders of the recorded worlds at frame steps; frames show the front view.
    rec = ro.RolloutConfig(max_steps=40, record_every=5, record_worlds=2)
    out = _run(ro.Engine(PIX, _goal_oracle("dense", 4), rec, TEXTS[:1]), reset_pix(_keys()),
               record=True)  # fmt: skip
    assert out["frames"].shape == (9, 2, 16, 16, 3) and out["frames"].dtype == np.uint8
    assert int(out["renders"]) == len(range(5, int(out["steps"]) + 1, 5))
    np.testing.assert_array_equal(out["frames"][0], first_images[:2])
    live = out["frame_sub"] >= 0
    assert live[0].all() and not live[-1].any()  # finished worlds are marked
    assert out["frames"][1:][live[1:]].std() > 0  # rendered frames, not blanks


# ------------------------------------------------------------------------------ chains


def test_chains_switch_subtasks_and_stop_at_the_first_failure():
    cfg = ro.RolloutConfig(max_steps=60)
    engine = ro.Engine(ENV, _instruction_oracle(), cfg, TEXTS, switch=_switch)
    chains = np.array([[0, 1, 0], [1, 2, 0], [2, 0, 1], [1, 0, 1]], np.int32)
    state = _with_task(reset(_keys(4)), chains[:, 0])
    out = _run(engine, state, chains)
    assert not out["policy_state"]["bad_tokens"].any()  # each subtask's own instruction
    np.testing.assert_array_equal(out["completed"], [3, 1, 0, 3])
    np.testing.assert_array_equal(out["success"], [[1, 1, 1], [1, 0, 0], [0, 0, 0], [1, 1, 1]])
    first = out["first"]
    assert (first[out["success"]] > 0).all() and (first[~out["success"]] == -1).all()
    # A failing world uses its subtask's whole budget and then stops: the loop ends with the
    # slowest world (worlds 1 and 2 fail on the unreachable goal).
    ends = [first[0].sum(), first[1, 0] + cfg.max_steps, cfg.max_steps, first[3].sum()]
    assert int(out["steps"]) == max(ends)

    with pytest.raises(ValueError, match="switch"):
        ro.Engine(ENV, _instruction_oracle(), cfg, TEXTS).run(
            None, reset(_keys(4)), jnp.asarray(chains), _keys(4), jnp.bool_(False)
        )


def test_chunked_rollouts_equal_one_batch_and_reuse_one_program():
    traces = []
    box = baselines.RandomConfig(low=(-0.3, -0.3, 0.05), high=(0.3, 0.3, 0.4), horizon=2)
    random = baselines.random_policy(box)

    def act(params, state, inp, rng):
        traces.append(1)  # runs only while tracing
        return random.act(params, state, inp, rng)

    policy = ro.Policy(random.init, act, 2, "keyframe", images=False, name="random")
    engine = ro.Engine(ENV, policy, ro.RolloutConfig(max_steps=30), TEXTS[:1])

    def chunk(indices, n):
        keys = ro.episode_keys(7, 1, indices)
        reset_keys, policy_keys = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
        out = _run(engine, reset(reset_keys), keys=policy_keys)
        final = out["state"].obs["proprio"]  # where the random keyframes led each world
        return {k: out[k] for k in ("success", "first", "calls")} | {
            "index": indices,
            "final": final,
        }

    whole = ro.run_chunked(7, 0, chunk)
    seen = []
    parts = ro.run_chunked(7, 3, chunk, progress=lambda done, partial: seen.append(done))
    assert seen == [3, 6, 7]
    np.testing.assert_array_equal(parts["index"], np.arange(7))
    for key in whole:
        np.testing.assert_array_equal(parts[key], whole[key], err_msg=key)
    assert len(traces) == 2  # one program for 7 worlds, one for chunks of 3 (padded last)
    calls = []
    early = ro.run_chunked(7, 3, lambda idx, n: calls.append(n) or {"i": idx}, stop=lambda: True)
    assert calls == [0] and early["i"].tolist() == [0, 1, 2]  # stopped after the first chunk
    gaps = np.linalg.norm(np.diff(whole["final"][:, :3], axis=0), axis=-1)
    assert gaps.min() > 1e-3  # the worlds really differ


def test_worlds_split_over_a_mesh_give_the_same_results():
    mesh = sharding.make_mesh(sharding.MeshConfig(), jax.devices()[:4])
    box = baselines.RandomConfig(low=(-0.3, -0.3, 0.05), high=(0.3, 0.3, 0.4), horizon=2)
    cfg = ro.RolloutConfig(max_steps=40)
    policy = baselines.random_policy(box)  # per-world keys: the worlds' batch must not matter
    alone = ro.Engine(ENV, policy, cfg, TEXTS, switch=_switch)
    split = ro.Engine(ENV, policy, cfg, TEXTS, switch=_switch, mesh=mesh)
    assert (alone.world_multiple, split.world_multiple) == (1, 4)

    def chunk(engine, indices):
        chains = np.stack([indices % 3, (indices + 1) % 3], 1).astype(np.int32)
        out = engine.run(None, _with_task(reset(_keys(len(indices))), chains[:, 0]),
                         jnp.asarray(chains), _keys(len(indices), 1), jnp.bool_(False))  # fmt: skip
        if engine is split:  # the program ran on the mesh: every output split over it
            assert len(out["success"].sharding.device_set) == 4
        host = jax.device_get(out)
        return {"success": host["success"], "first": host["first"], "calls": host["calls"],
                "final": host["state"].obs["proprio"]}  # fmt: skip

    whole = chunk(alone, np.arange(8))
    parts = chunk(split, np.arange(8))
    for key in whole:
        np.testing.assert_array_equal(parts[key], whole[key], err_msg=key)
    assert whole["success"].any() and not whole["success"].all()  # a real mix
    # run_chunked rounds a chunk up to the mesh's multiple: 7 chains run as 8 worlds.
    shapes = []
    out = ro.run_chunked(7, 0, lambda idx, n: shapes.append(len(idx)) or {"i": idx}, multiple=4)
    assert shapes == [8] and out["i"].tolist() == list(range(7))
    with pytest.raises(ValueError, match="6 worlds do not split over the mesh's 4 devices"):
        split.run(None, reset(_keys(6)), jnp.zeros((6, 2), jnp.int32), _keys(6), jnp.bool_(False))


def test_random_policy_scores_near_zero_where_the_oracle_always_succeeds():
    box = baselines.RandomConfig(low=(-0.3, -0.3, 0.05), high=(0.3, 0.3, 0.4), horizon=4)
    cfg = ro.RolloutConfig(max_steps=90)  # 0.9 m of travel at 0.3 m/s: any goal
    random = _run(ro.Engine(ENV, baselines.random_policy(box), cfg, TEXTS[:1]), reset(_keys(64)))
    oracle = _run(ro.Engine(ENV, _goal_oracle("keyframe", 2), cfg, TEXTS[:1]), reset(_keys(64)))
    assert oracle["success"].all() and random["success"].mean() < 0.05
    assert (random["calls"] >= 1).all()


def test_episode_keys_depend_on_seed_stream_and_index_only():
    a = jax.random.key_data(ro.episode_keys(0, 5, np.array([3, 4])))
    b = jax.random.key_data(ro.episode_keys(0, 5, np.array([9, 3])))
    np.testing.assert_array_equal(a[0], b[1])
    data = jax.random.key_data(jax.random.fold_in(jax.random.key(0), 3))  # data-generation key
    assert not (a[0] == data).all()
    assert not (a == jax.random.key_data(ro.episode_keys(1, 5, np.array([3, 4])))).all()


# ------------------------------------------------------------------------------ errors


def test_bad_policies_configs_and_inputs_raise_clear_errors():
    def wrong(params, state, inp, rng):
        return jnp.zeros((inp.new_task.shape[0], 3, 7)), state

    policy = ro.Policy(lambda p, i, r: {}, wrong, 2, "dense", images=False, name="wrong")
    engine = ro.Engine(ENV, policy, ro.RolloutConfig(max_steps=5), TEXTS[:1])
    with pytest.raises(ValueError, match=r"'wrong'.*\[6, 2, 7\]"):
        _run(engine, reset(_keys()))
    with pytest.raises(ValueError, match="mode"):
        ro.Policy(None, None, mode="planner")
    with pytest.raises(ValueError, match="horizon"):
        ro.Policy(None, None, horizon=0)
    with pytest.raises(ValueError, match="max_steps"):
        ro.RolloutConfig(max_steps=0)
    with pytest.raises(ValueError, match="gripper_steps"):
        ro.KeyframeConfig(gripper_steps=-1)
    with pytest.raises(ValueError, match="empty"):
        ro.Engine(ENV, policy, ro.RolloutConfig(), ())
    with pytest.raises(ValueError, match="tokenize"):
        bad = ro.Policy(policy.init, wrong, tokenize=lambda texts: np.zeros(3, np.int32))
        ro.Engine(ENV, bad, ro.RolloutConfig(), TEXTS)
    from envs_mjx.trivial import BoxPush

    with pytest.raises(ValueError, match="size 2"):
        ro.Engine(BoxPush(), policy, ro.RolloutConfig(), TEXTS)
    rec = ro.Engine(ENV, _goal_oracle(), ro.RolloutConfig(max_steps=5, record_every=2), TEXTS[:1])
    with pytest.raises(ValueError, match="rgb/front"):
        _run(rec, reset(_keys()))
    with pytest.raises(ValueError, match="at least one"):
        ro.run_chunked(0, 2, lambda i, n: {})
    with pytest.raises(ValueError, match="RandomConfig"):
        baselines.RandomConfig(low=(0.5, 0, 0), high=(0.1, 1, 1))


def test_byte_tokens_pad_with_zero():
    ids = ro.byte_tokens(["ab", "abc"])
    np.testing.assert_array_equal(ids, [[98, 99, 0], [98, 99, 100]])


def test_rollout_program_lowers_for_tpu():
    cfg = ro.RolloutConfig(max_steps=10, record_every=2, record_worlds=2)
    engine = ro.Engine(PIX, _goal_oracle("keyframe", 2, images=True), cfg, TEXTS, switch=_switch)
    state = jax.eval_shape(jax.vmap(PIX.reset), _keys(4))
    tasks = jax.ShapeDtypeStruct((4, 2), jnp.int32)
    assert_lowers(engine.run, None, state, tasks, _keys(4), jnp.bool_(True))


# ------------------------------------------------------------------------ behaviour cloning


def _demos(n=12, steps=36, every=6):
    """Oracle episodes of the pixel env in the schema (front view every `every` steps)."""
    state = reset_pix(_keys(n, seed=3))
    step = jax.jit(jax.vmap(PIX.step))
    frames, proprio, actions = [], [], []
    for t in range(steps):
        obs = jax.device_get(state.obs)
        goal, cur = obs["goal"], obs["proprio"]
        act = np.concatenate([goal, cur[:, 3:6], np.ones((n, 1), np.float32)], -1)
        if t % every == 0:
            frames.append(obs["rgb/front"])
        proprio.append(cur)
        actions.append(act)
        state = step(state, jnp.asarray(act))
    frames, proprio, actions = np.stack(frames, 1), np.stack(proprio, 1), np.stack(actions, 1)
    empty = np.zeros((len(range(0, steps, every)), 1, 16, 16), np.float32)
    return [
        Episode(episode_id=f"reach/{b}", source="test", task="reach", instruction=TEXTS[0],
                objects=(), success=True, views=("front",),
                frame_steps=np.arange(0, steps, every, dtype=np.int32), rgb=frames[b][:, None],
                depth=empty, intrinsics=np.zeros((len(empty), 1, 3, 3), np.float32),
                cam2world=np.zeros((len(empty), 1, 4, 4), np.float32), proprio=proprio[b],
                actions=actions[b])
        for b in range(n)
    ]  # fmt: skip


def test_bc_trains_on_demos_and_runs_through_the_engine():
    cfg = baselines.BCConfig(image_size=(16, 16), channels=(8, 16), embed=8, hidden=32,
                             horizon=6, steps=300, batch_size=32, learning_rate=1e-2)  # fmt: skip
    episodes = _demos()
    data = baselines.bc_examples(cfg, episodes)
    assert data["image"].shape == (12 * 6, 16, 16, 3) and data["actions"].shape == (72, 6, 7)
    policy, params, metrics = baselines.train_bc(cfg, episodes=episodes, seed=0)
    assert metrics["final_loss"] < 0.25 * metrics["first_loss"]
    engine = ro.Engine(PIX, policy, ro.RolloutConfig(max_steps=30), TEXTS[:1])
    out = _run(engine, reset_pix(_keys()), params=params)
    first = np.where(out["success"][:, 0], out["first"][:, 0], 30)
    np.testing.assert_array_equal(out["calls"], np.ceil(first / 6))  # dense chunks of 6

    tx = baselines.bc_optimizer(cfg)
    graphdef = nnx.split(cfg.create(nnx.Rngs(0)), nnx.Param)[0]
    step = baselines.bc_train_step(cfg, graphdef, tx)
    spec = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in data.items()}
    assert_lowers(step, params, tx.init(params), spec, jax.random.key(0))
    state = jax.eval_shape(jax.vmap(PIX.reset), _keys(4))
    tasks = jax.ShapeDtypeStruct((4, 1), jnp.int32)
    assert_lowers(engine.run, params, state, tasks, _keys(4), jnp.bool_(False))

    with pytest.raises(ValueError, match="image_size"):
        baselines.bc_examples(baselines.BCConfig(image_size=(32, 32)), episodes)
    with pytest.raises(ValueError, match="max_tokens"):
        baselines.BCConfig(max_tokens=4).tokenize(["a longer instruction"])
