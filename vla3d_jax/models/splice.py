"""Scene splicing: insert each scene's Q-Former embeddings into the LLM input sequence right after
its `<scene>` token, at a fixed output length so that it jits with static shapes.

Contract (per sample, over the attended positions of the prompt, mask == 1):

* The k-th `<scene>` token (k < S) is followed by the Q embeddings of scene slot k; every later
  token shifts right by Q per scene inserted before it. The output has length L + S*Q.
* A scene slot without a `<scene>` token (fewer tokens than S) is not inserted: its positions are
  -1 and its Q places become trailing padding (mask 0, zero embeddings) at the end.
* `<scene>` tokens beyond the S-th stay plain tokens with no scene after them.
* A slot whose `scene_valid` is False is inserted but masked out (mask 0).
* `<scene>` ids at masked (padding) positions are ignored.

Under jit a mismatch cannot raise, so `splice_scenes` returns `num_scene_tokens` (all attended
`<scene>` tokens, including those beyond S) for the caller to compare with the number of
scenes; `check_scene_tokens` does that eagerly and raises a clear error.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from vla3d_jax.geometry import check_shape


class Spliced(NamedTuple):
    """The spliced sequence, T = L + S*Q."""

    embeds: jax.Array  # [B, T, D]
    mask: jax.Array  # [B, T], same dtype as the input mask
    scene_positions: jax.Array  # [B, S, Q] int32 where each scene query landed; -1: not inserted
    token_positions: jax.Array  # [B, L] int32 where each input token landed
    num_scene_tokens: jax.Array  # [B] int32 attended <scene> tokens in the input


def _splice_one(embeds, ids, mask, scenes, scene_valid, scene_token_id):
    """One sample: embeds [L, D], ids [L], mask [L], scenes [S, Q, D], scene_valid [S]."""
    length, num_slots, num_queries = ids.shape[0], scenes.shape[0], scenes.shape[1]
    total = length + num_slots * num_queries
    is_scene = (ids == scene_token_id) & (mask != 0)
    inclusive = jnp.cumsum(is_scene.astype(jnp.int32))  # the k-th <scene> token holds k + 1
    before = inclusive - is_scene
    token_pos = jnp.arange(length) + num_queries * jnp.minimum(before, num_slots)
    # Slot index of each placed <scene> token; num_slots (out of range) for every other token.
    slot = jnp.where(is_scene & (inclusive <= num_slots), inclusive - 1, num_slots)
    start = jnp.full(num_slots, -1, jnp.int32).at[slot].set(token_pos + 1, mode="drop")
    scene_pos = jnp.where(start[:, None] >= 0, start[:, None] + jnp.arange(num_queries), -1)
    flat = jnp.where(scene_pos >= 0, scene_pos, total).reshape(-1)  # `total` is dropped

    out = jnp.zeros((total,) + embeds.shape[1:], embeds.dtype).at[token_pos].set(embeds)
    out = out.at[flat].set(scenes.reshape((-1,) + embeds.shape[1:]), mode="drop")
    out_mask = jnp.zeros(total, mask.dtype).at[token_pos].set(mask)
    slot_mask = jnp.repeat(scene_valid, num_queries).astype(mask.dtype)
    out_mask = out_mask.at[flat].set(slot_mask, mode="drop")
    return Spliced(
        out, out_mask, scene_pos.astype(jnp.int32), token_pos.astype(jnp.int32), inclusive[-1]
    )


@functools.partial(jax.jit, static_argnames=("scene_token_id",))
def splice_scenes(
    embeds: ArrayLike,
    ids: ArrayLike,
    mask: ArrayLike,
    scenes: ArrayLike,
    scene_token_id: int,
    scene_valid: ArrayLike | None = None,
) -> Spliced:
    """Insert scene embeddings after the `<scene>` tokens (see the module docstring).

    embeds: [B, L, D] token embeddings; ids: [B, L] token ids; mask: [B, L] attention mask
    (bool or 0/1); scenes: [B, S, Q, D]; scene_valid: [B, S] bool (None: all slots valid).
    """
    embeds, ids, mask, scenes = map(jnp.asarray, (embeds, ids, mask, scenes))
    check_shape("embeds", embeds, ("B", "L", "D"), batch=False)
    check_shape("ids", ids, embeds.shape[:2], batch=False)
    check_shape("mask", mask, embeds.shape[:2], batch=False)
    check_shape("scenes", scenes, (embeds.shape[0], "S", "Q", embeds.shape[2]), batch=False)
    if scene_valid is None:
        scene_valid = jnp.ones(scenes.shape[:2], bool)
    scene_valid = jnp.asarray(scene_valid, bool)
    check_shape("scene_valid", scene_valid, scenes.shape[:2], batch=False)
    splice = functools.partial(_splice_one, scene_token_id=scene_token_id)
    return jax.vmap(splice)(embeds, ids, mask, scenes.astype(embeds.dtype), scene_valid)


def check_scene_tokens(
    ids: ArrayLike,
    mask: ArrayLike,
    scene_token_id: int,
    scene_valid: ArrayLike,
) -> None:
    """Eagerly raise a ValueError unless every sample's attended `<scene>` tokens match its
    scenes one to one.

    ids, mask: [B, L]; scene_valid: [B, S] bool, the filled scene slots, which must come first
    (an int S means every sample has S scenes).
    """
    ids, mask = np.asarray(ids), np.asarray(mask)
    check_shape("ids", ids, ("B", "L"), batch=False)
    check_shape("mask", mask, ids.shape, batch=False)
    if isinstance(scene_valid, int | np.integer):
        scene_valid = np.ones((ids.shape[0], int(scene_valid)), bool)
    scene_valid = np.asarray(scene_valid, bool)
    check_shape("scene_valid", scene_valid, (ids.shape[0], "S"), batch=False)
    num_scenes = scene_valid.sum(axis=-1)
    gaps = np.nonzero(np.any(scene_valid[:, 1:] & ~scene_valid[:, :-1], axis=-1))[0]
    if gaps.size:
        raise ValueError(
            f"scene_valid must fill slots in order (valid first); sample(s) "
            f"{gaps[:5].tolist()} have a valid slot after an empty one: {scene_valid[gaps[0]]}"
        )
    found = np.sum((ids == scene_token_id) & (mask != 0), axis=-1)
    bad = np.nonzero(found != num_scenes)[0]
    if bad.size:
        details = ", ".join(
            f"sample {b}: {found[b]} <scene> token(s) for {num_scenes[b]} scene(s)" for b in bad[:5]
        )
        more = f" (and {bad.size - 5} more)" if bad.size > 5 else ""
        raise ValueError(
            f"<scene> tokens (id {scene_token_id}) do not match the scenes given: "
            f"{details}{more}; at most {scene_valid.shape[1]} scene slots per sample"
        )
