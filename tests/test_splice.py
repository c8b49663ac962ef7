"""Scene splicing on hand-built prompts, against a per-token numpy reference, and its checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vla3d_jax.models.splice import check_scene_tokens, splice_scenes
from vla3d_jax.testing import assert_lowers

SC, PAD = 9, 0  # the <scene> id and the padding id of these examples
S, Q = 2, 2


def scene_values(batch: int) -> np.ndarray:
    """scenes [B, S, Q, 1] whose value 100*(b+1) + 10*s + q names where it came from."""
    b, s, q = np.meshgrid(np.arange(batch), np.arange(S), np.arange(Q), indexing="ij")
    return (100 * (b + 1) + 10 * s + q)[..., None].astype(np.float32)


def run(ids, mask, scene_valid=None):
    ids, mask = np.asarray(ids), np.asarray(mask)
    embeds = ids[..., None].astype(np.float32)  # each token's embedding is its id
    return splice_scenes(embeds, ids, mask, scene_values(len(ids)), SC, scene_valid)


def reference(ids, mask, scenes, scene_valid):
    """Token by token: copy, and after each of the first S attended <scene> tokens insert its
    scene; then pad to L + S*Q."""
    out, out_mask, positions = [], [], np.full((S, Q), -1)
    seen = 0
    for i, m in zip(ids, mask, strict=True):
        out.append(float(i))
        out_mask.append(int(m))
        if i == SC and m and seen < S:
            positions[seen] = len(out) + np.arange(Q)
            out += list(scenes[seen, :, 0])
            out_mask += [int(scene_valid[seen])] * Q
            seen += 1
    pad = len(ids) + S * Q - len(out)
    return np.array(out + [0.0] * pad), np.array(out_mask + [0] * pad), positions


def test_hand_built_prompts():
    ids = [
        [5, SC, 6, SC, 7, PAD, PAD, PAD],  # two scenes, right padding
        [SC, 4, 4, PAD, PAD, PAD, PAD, PAD],  # one scene; slot 1 empty
        [3, 3, 3, 3, 3, 3, 3, 3],  # no scene at all, no padding
        [SC, SC, SC, 1, PAD, PAD, SC, PAD],  # a third <scene>, and one in the padding
    ]
    mask = [[1] * 5 + [0] * 3, [1] * 3 + [0] * 5, [1] * 8, [1] * 4 + [0] * 4]
    valid = np.array([[True, True], [True, False], [False, False], [True, True]])
    out = run(ids, mask, valid)
    e = np.asarray(out.embeds[..., 0])
    np.testing.assert_array_equal(
        e[0], [5, SC, 100, 101, 6, SC, 110, 111, 7, PAD, PAD, PAD])  # fmt: skip
    np.testing.assert_array_equal(np.asarray(out.mask[0]), [1] * 9 + [0] * 3)
    np.testing.assert_array_equal(out.scene_positions[0], [[2, 3], [6, 7]])
    np.testing.assert_array_equal(e[1], [SC, 200, 201, 4, 4] + [PAD] * 7)
    np.testing.assert_array_equal(np.asarray(out.mask[1]), [1] * 5 + [0] * 7)
    np.testing.assert_array_equal(out.scene_positions[1], [[1, 2], [-1, -1]])
    np.testing.assert_array_equal(e[2], [3] * 8 + [0] * 4)
    np.testing.assert_array_equal(np.asarray(out.mask[2]), [1] * 8 + [0] * 4)
    np.testing.assert_array_equal(out.scene_positions[2], -np.ones((S, Q)))
    np.testing.assert_array_equal(e[3], [SC, 400, 401, SC, 410, 411, SC, 1, PAD, PAD, SC, PAD])
    assert out.num_scene_tokens.tolist() == [2, 1, 0, 3]
    assert out.mask.dtype == jnp.asarray(mask).dtype  # the mask keeps its dtype


def test_invalid_slot_is_inserted_masked():
    out = run([[SC, 2, SC, 3]], [[1, 1, 1, 1]], np.array([[True, False]]))
    np.testing.assert_array_equal(out.embeds[0, :, 0], [SC, 100, 101, 2, SC, 110, 111, 3])
    np.testing.assert_array_equal(out.mask[0], [1, 1, 1, 1, 1, 0, 0, 1])


def test_matches_the_reference_on_random_prompts():
    rng = np.random.default_rng(0)
    batch, length = 16, 12
    ids = rng.choice([1, 2, 3, SC], size=(batch, length), p=[0.3, 0.3, 0.2, 0.2])
    lengths = rng.integers(1, length + 1, batch)
    mask = (np.arange(length) < lengths[:, None]).astype(np.int32)
    valid = rng.random((batch, S)) < 0.8
    out = run(ids, mask, valid)
    for b in range(batch):
        e, m, positions = reference(ids[b], mask[b], scene_values(batch)[b], valid[b])
        np.testing.assert_array_equal(out.embeds[b, :, 0], e)
        np.testing.assert_array_equal(out.mask[b], m)
        np.testing.assert_array_equal(out.scene_positions[b], positions)
        # Every input token can be found again where token_positions says.
        np.testing.assert_array_equal(out.embeds[b, out.token_positions[b], 0], ids[b])


def test_check_scene_tokens():
    ids = np.array([[SC, 1, SC, PAD], [SC, 1, 1, PAD]])
    mask = np.array([[1, 1, 1, 0], [1, 1, 1, 0]])
    check_scene_tokens(ids, mask, SC, np.array([[True, True], [True, False]]))
    with pytest.raises(ValueError, match="sample 1: 1 <scene> token"):
        check_scene_tokens(ids, mask, SC, 2)
    with pytest.raises(ValueError, match="in order"):
        check_scene_tokens(ids, mask, SC, np.array([[True, True], [False, True]]))
    with pytest.raises(ValueError, match="sample 0: 2 <scene> token"):
        check_scene_tokens(ids, mask, SC, np.array([[True, False], [True, False]]))


def test_shape_errors_name_the_argument():
    with pytest.raises(ValueError, match="scenes"):
        splice_scenes(jnp.zeros((2, 4, 3)), jnp.zeros((2, 4), int), jnp.ones((2, 4)),
                      jnp.zeros((2, 1, 2, 5)), SC)  # fmt: skip
    with pytest.raises(ValueError, match="ids"):
        splice_scenes(jnp.zeros((2, 4, 3)), jnp.zeros((2, 5), int), jnp.ones((2, 4)),
                      jnp.zeros((2, 1, 2, 3)), SC)  # fmt: skip


def test_lowers():
    spec = (
        jax.ShapeDtypeStruct((4, 16, 8), jnp.bfloat16),
        jax.ShapeDtypeStruct((4, 16), jnp.int32),
        jax.ShapeDtypeStruct((4, 16), jnp.int32),
        jax.ShapeDtypeStruct((4, 2, 3, 8), jnp.float32),
    )
    assert_lowers(lambda *args: splice_scenes(*args, scene_token_id=SC), *spec)
