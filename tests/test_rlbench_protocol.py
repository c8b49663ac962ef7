"""The RLBench-like protocol: columns, episode order and instruction table, the unseen-colour
column's resets merged into a chunk, the scripted expert reaching its known success (100%)
through the rollout engine, and the results table.

MJX compiles dominate: one rlbench env without images (the seen config) shared by the module,
two programs: its batched reset and the expert's rollout (2 episodes of each of the three seen
columns). The unseen env's reset is replaced by a stub where only the merge is under test (its
variation logic is envs_mjx's, tested there). The random policy is scored on the trivial env
(tests/test_rollout.py): a second rollout program here would double the compile time.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx.env import State
from envs_mjx.tasks import rlbench as rb
from envs_mjx.tasks import rlbench_expert
from vla3d_jax.eval import baselines, protocol
from vla3d_jax.eval import rlbench as rbe
from vla3d_jax.eval.rollout import byte_tokens

SEEN = ("knife", "umbrella", "cup")


@functools.cache
def _envs():
    return rbe.make_envs(views=())


def _eval(**overrides) -> rbe.RLBenchEval:
    envs = _envs()
    policy = baselines.expert_policy(rlbench_expert.rlbench_expert(envs[0]))
    cfg = rbe.RLBenchEvalConfig(**{"episodes": 2, "columns": SEEN, "max_steps": 200, **overrides})
    return rbe.RLBenchEval(envs, policy, cfg)


def test_columns_instructions_and_config():
    texts = rbe.instruction_texts()
    assert len(texts) == 2 + len(rb.PALETTE)
    assert texts[0] == "put the knife on the chopping board"
    assert texts[2 + 12] == "pick up the olive cup"
    info = {"task_id": jnp.array([0, 1, 2, 2]), "variation": jnp.array([0, 0, 0, 13])}
    zero = jnp.zeros(4)
    state = State(data=None, obs={}, reward=zero, done=zero, metrics={}, info=info)
    index = jax.vmap(rbe.instruction_index)(state)
    np.testing.assert_array_equal(index, [0, 1, 2, 15])  # cup rows start at 2
    np.testing.assert_array_equal(
        rbe.episode_columns(rbe.COLUMNS, np.arange(6)), [0, 1, 2, 3, 0, 1]
    )
    seen, unseen = _envs()
    assert seen.config.variation == 0 and unseen.config.variation is None
    assert unseen.config.variation_set == "unseen"
    with pytest.raises(ValueError, match="columns"):
        rbe.RLBenchEvalConfig(columns=("knife", "spoon"))
    with pytest.raises(ValueError, match="columns"):
        rbe.RLBenchEvalConfig(columns=("knife", "knife"))
    with pytest.raises(ValueError, match="make_envs"):
        rbe.RLBenchEval((unseen, seen), baselines.random_policy())
    # Test keys never coincide with the data-generation keys of the same seed and index.
    ev_keys = jax.random.key_data(rbe.episode_keys(0, rbe.RLBENCH_STREAM, np.arange(4)))
    data_keys = jax.random.key_data(
        jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(
            jnp.arange(4, dtype=jnp.uint32)
        )
    )
    assert not (ev_keys[:, None] == data_keys[None]).all(-1).any()


def test_unseen_column_resets_are_merged_into_the_chunk():
    ev = _eval(columns=rbe.COLUMNS)

    def fake_unseen(keys, tasks):  # the seen reset, marked as an unseen colour
        state = ev.reset_seen(keys, tasks)
        return state.replace(info={**state.info, "variation": jnp.full_like(tasks, 13)})

    ev.reset_unseen = fake_unseen
    state, _, column = ev.initial_states(np.arange(6))  # the batch size of the other tests
    np.testing.assert_array_equal(column, [0, 1, 2, 3, 0, 1])
    np.testing.assert_array_equal(state.info["variation"], [0, 0, 0, 13, 0, 0])
    np.testing.assert_array_equal(state.info["task_id"], [0, 1, 2, 2, 0, 1])


def test_expert_reaches_its_known_success_through_the_engine():
    ev = _eval()
    out = ev.run()
    s = out["summary"]["columns"]
    assert {k: v["rate"] for k, v in s.items()} == {c: 1.0 for c in SEEN}, s
    assert not out["diverged"].any()
    # The expert's measured mean steps are 120 / 89 / 72 (BUILD_NOTES, 256 episodes each).
    assert 80 < s["knife"]["mean_steps"] < 160 and 40 < s["cup"]["mean_steps"] < 120
    np.testing.assert_array_equal(out["calls"], out["first"])  # one call per step (dense, K=1)
    table = protocol.rlbench_table([("expert", out["summary"])], paper=False)
    assert table.splitlines()[2] == "| expert | 100.0 | 100.0 | 100.0 |"


def test_rlbench_table_layout_and_paper_rows():
    columns = {c: {"rate": r} for c, r in zip(rbe.COLUMNS, (0.5, 0.25, 1.0, 0.0), strict=True)}
    lines = protocol.rlbench_table([("bc", {"columns": columns})]).splitlines()
    assert lines[0] == "| method | Put Knife | Take Umbrella | Pick up Cup | Pick up Cup (unseen) |"
    assert lines[2] == "| bc | 50.0 | 25.0 | 100.0 | 0.0 |"
    assert "| LanCon-Learn (paper, original RLBench) | 28.8 | 45.6 | 23.2 | – |" in lines
    assert byte_tokens(rbe.instruction_texts()).shape[0] == 22
