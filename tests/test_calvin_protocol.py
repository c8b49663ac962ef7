"""The CALVIN-like protocol: chain sampling (preconditions in order, no repeated category,
deterministic per seed and chain index), the summary metrics, the scripted expert completing
chains through the one-program rollout engine (subtasks switched without a reset), TPU lowering
of that program, and the report pieces (tables, protocol card, image strips).

MJX compiles dominate: one playtable env without images, shared by the module; its batched reset
and the chain program are compiled once (3 chains of 2 subtasks).
"""

import functools
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import experts
from envs_mjx.tasks import playtable as pt
from vla3d_jax.eval import baselines, calvin, protocol
from vla3d_jax.testing import assert_lowers

TASKS = pt.PLAYTABLE_TASKS


def _syms(n: int, seed: int = 0) -> list[dict[str, int]]:
    """Initial symbolic states like the generic reset's: fixtures at random, blocks on the
    table or in the sliding cabinet."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        sym = {k: int(rng.integers(2)) for k in pt.FIXTURE_KEYS}
        sym |= {b: int(rng.choice([pt.TABLE, pt.SLIDER])) for b in pt.BLOCKS}
        out.append(sym)
    return out


def _check_chain(sym: dict, chain) -> None:
    cats = [TASKS[i].category for i in chain]
    assert len(set(cats)) == len(cats), cats
    state = dict(sym)
    for i in chain:
        assert bool(TASKS[i].precondition(state)), (TASKS[i].name, state)
        state = {k: int(v) for k, v in TASKS[i].apply_effects(state).items()}


# --------------------------------------------------------------------------- chain sampling


def test_chains_are_valid_deterministic_and_depend_on_the_index_only():
    syms = _syms(40)
    idx = np.arange(40)
    chains = calvin.sample_chains(TASKS, syms, idx, seed=0, length=5)
    assert chains.shape == (40, 5) and chains.dtype == np.int32
    for sym, chain in zip(syms, chains, strict=True):
        _check_chain(sym, chain)
    np.testing.assert_array_equal(chains, calvin.sample_chains(TASKS, syms, idx, 0, 5))
    flipped = calvin.sample_chains(TASKS, syms[::-1], idx[::-1], 0, 5)
    np.testing.assert_array_equal(flipped[::-1], chains)  # chunking cannot change a chain
    other = calvin.sample_chains(TASKS, syms, idx, seed=1, length=5)
    assert (other != chains).any()
    assert len({TASKS[i].category for i in chains.ravel()}) >= 8  # they cover the task space
    drawer = [t for t in TASKS if t.category == "drawer"]  # one category: no chain of 2
    with pytest.raises(ValueError, match="chain 3"):
        calvin.sample_chains(drawer, syms[:1], np.array([3]), 0, length=2)


def test_initial_state_resets_are_fixture_tasks_drawn_per_index():
    idx = np.arange(200)
    first = calvin.reset_tasks(TASKS, 0, idx)
    assert {TASKS[i].category for i in first} == set(pt.FIXTURE_KEYS)
    np.testing.assert_array_equal(first[5:7], calvin.reset_tasks(TASKS, 0, np.array([5, 6])))
    assert (calvin.reset_tasks(TASKS, 1, idx) != first).any()


def test_summary_counts_tasks_in_a_row_and_attempts():
    names = ("a", "b", "c")
    chains = np.array([[0, 1, 2], [1, 0, 2], [2, 1, 0], [0, 2, 1]])
    success = np.array([[1, 1, 1], [1, 0, 1], [0, 1, 1], [1, 1, 0]], bool)  # later hits ignored
    s = calvin.summarise(chains, success, names)
    np.testing.assert_allclose(s["in_a_row"], [0.75, 0.5, 0.25])
    assert s["avg_len"] == pytest.approx(sum(s["in_a_row"])) and s["chains"] == 4
    # a: attempted in chains 0 (ok), 1 (failed: position 1), 3 (ok) -> 2 / 3; chain 2 stops
    # before its a. c: chains 0 (ok), 2 (failed), 3 (ok).
    assert s["tasks"]["a"] == {"attempts": 3, "successes": 2, "rate": pytest.approx(2 / 3)}
    assert s["tasks"]["b"]["attempts"] == 3 and s["tasks"]["c"]["attempts"] == 3


def test_config_validation():
    with pytest.raises(ValueError, match="chains"):
        calvin.CalvinConfig(chains=0)
    with pytest.raises(ValueError, match="chunk"):
        calvin.CalvinConfig(chunk=-1)


# ------------------------------------------------------------------------- the expert


@functools.cache
def _eval() -> calvin.CalvinEval:
    env = pt.PlaytableEnv(pt.PlaytableConfig(views=()))
    policy = baselines.expert_policy(experts.playtable_expert(env))
    cfg = calvin.CalvinConfig(chains=3, length=2, steps_per_task=200, seed=0)
    return calvin.CalvinEval(env, policy, cfg)


def test_expert_completes_chains_in_one_program():
    ev = _eval()
    _, syms, _ = ev.initial_states(np.arange(3))
    for sym in syms:  # CALVIN-like initial states
        assert all(sym[b] in (pt.TABLE, pt.SLIDER) for b in pt.BLOCKS), sym
    out = ev.run()
    chains = out["chain"]
    np.testing.assert_array_equal(chains, calvin.sample_chains(TASKS, syms, np.arange(3), 0, 2))
    for sym, chain in zip(syms, chains, strict=True):
        _check_chain(sym, chain)
    done = zip(chains, out["completed"], strict=True)
    failed = [[TASKS[i].name for i in c] for c, n in done if n < 2]
    assert not failed, f"the expert failed chains {failed}"
    assert (out["first"] > 0).all() and not out["diverged"].any()
    s = out["summary"]
    assert s["in_a_row"] == [1.0, 1.0] and s["avg_len"] == 2.0 and s["diverged"] == 0
    assert sum(t["attempts"] for t in s["tasks"].values()) == 6


def test_chain_program_lowers_for_tpu():
    ev = _eval()
    state = jax.eval_shape(
        ev.reset, jax.random.split(jax.random.key(0), 3), jnp.zeros(3, jnp.int32)
    )
    tasks = jax.ShapeDtypeStruct((3, 2), jnp.int32)
    keys = jax.random.split(jax.random.key(1), 3)
    assert_lowers(ev.engine.run, None, state, tasks, keys, jnp.bool_(False))


# ---------------------------------------------------------------------------- reports


def test_tables_card_report_and_strips(tmp_path):
    chains = np.array([[0, 1, 2, 0, 1]] * 4)
    success = np.array([[1, 1, 0, 0, 0], [1, 0, 0, 0, 0], [1, 1, 1, 1, 1], [0, 0, 0, 0, 0]], bool)
    s = calvin.summarise(chains, success, ("a", "b", "c"))
    table = protocol.calvin_table([("ours", s)])
    lines = table.splitlines()
    assert lines[0] == "| method | 1 | 2 | 3 | 4 | 5 | avg. len |"
    assert lines[2] == "| ours | 75.0 | 50.0 | 25.0 | 25.0 | 25.0 | 2.00 |"
    assert "| 3D-VLA (paper, original CALVIN) | 44.7 | 16.3 | 8.1 | 1.6 | 0.0 | 0.71 |" in lines
    assert "| a | 5 | 80.0 |" in protocol.task_table(s["tasks"])
    card = protocol.ProtocolCard(
        suite="calvin", policy="ours", episodes=4, episodes_per_column=None, subtasks=5, seed=3,
        key_stream=calvin.CHAIN_STREAM, step_budget=360, call_budget=0, control_hz=30.0,
        policy_mode="keyframe", policy_horizon=4, views=("front",), image_size=(64, 64),
        deviations=protocol.CALVIN_DEVIATIONS,
    )  # fmt: skip
    md = card.to_markdown()
    for text in ("4 chains of 5 subtasks", "360 control steps per subtask", "30 Hz", "0xCA17",
                 "push_into_drawer", "keyframe, 4 per call", "front at 64x64"):  # fmt: skip
        assert text in md, text
    paths = protocol.write_report(tmp_path, card, table, s)
    saved = json.loads(paths["json"].read_text())
    assert saved["card"]["seed"] == 3 and saved["summary"]["in_a_row"][0] == 0.75
    assert table in paths["markdown"].read_text()

    frames = np.random.default_rng(0).integers(0, 255, (20, 32, 48, 3), dtype=np.uint8)
    labels = ["open_drawer"] * 15 + [""] * 5
    path = protocol.save_strip(tmp_path / "s" / "chain.png", frames, labels, every=10)
    img = cv2.imread(str(path))
    scale = 3  # 48 px frames scaled to at least 128
    assert img.shape[0] == 32 * scale + 30 and img.shape[1] == 12 * 48 * scale + 11 * 2
    with pytest.raises(ValueError, match="uint8"):
        protocol.save_strip(tmp_path / "x.png", frames.astype(np.float32), labels, 10)
    with pytest.raises(ValueError, match="empty"):
        protocol.save_strip(tmp_path / "x.png", frames, [""] * 20, 10)
