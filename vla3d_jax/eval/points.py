"""Point-cloud goal metric: Chamfer-L1 between masked, batched clouds, chunked to bound memory.

Chamfer-L1 (the 3D-VLA / Point-E convention) is the mean *unsquared* Euclidean distance from each
point to its nearest neighbour in the other cloud, averaged over the two directions:

    CD-L1(A, B) = ( mean_{a in A} min_{b in B} |a - b|  +  mean_{b in B} min_{a in A} |a - b| ) / 2

Clouds are compared as given; normalise them first (`geometry.normalize_unit_sphere` over the
union of start and goal) to match the paper's protocol. The [N, M] distance matrix is never built
whole: rows of A are scanned in chunks, so memory is O(chunk * M).
"""

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.typing import ArrayLike


def _cloud(name: str, x: ArrayLike, valid: ArrayLike | None) -> tuple[jax.Array, jax.Array]:
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != 3:
        raise ValueError(f"{name} must be [B, N, 3] points, got shape {x.shape}")
    if valid is None:
        return x, jnp.ones(x.shape[:2], bool)
    valid = jnp.asarray(valid)
    if valid.shape != x.shape[:2] or valid.dtype != jnp.bool_:
        raise ValueError(
            f"{name}_valid must be bool {x.shape[:2]}, got {valid.dtype} {valid.shape}"
        )
    return x, valid


@functools.partial(jax.jit, static_argnames="chunk")
def nearest_distances(
    a: ArrayLike,
    b: ArrayLike,
    a_valid: ArrayLike | None = None,
    b_valid: ArrayLike | None = None,
    chunk: int = 512,
) -> tuple[jax.Array, jax.Array]:
    """Unsquared nearest-neighbour distances both ways.

    a: [B, N, 3], b: [B, M, 3], masks [B, N] / [B, M] (default all valid). Returns a_to_b [B, N]
    (distance from each point of a to the nearest valid point of b) and b_to_a [B, M]; +inf when
    the other cloud has no valid point. Entries of invalid points hold values that mean nothing.
    """
    a, a_valid = _cloud("a", a, a_valid)
    b, b_valid = _cloud("b", b, b_valid)
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"a and b must have one batch size, got {a.shape[0]} and {b.shape[0]}")
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be an int >= 1, got {chunk!r}")
    batch, n = a.shape[:2]
    chunk = min(chunk, n)
    pad = -n % chunk
    a = jnp.pad(a, ((0, 0), (0, pad), (0, 0)))
    a_valid = jnp.pad(a_valid, ((0, 0), (0, pad)))  # padding rows are invalid
    a_chunks = a.reshape(batch, -1, chunk, 3).swapaxes(0, 1)  # [C, B, chunk, 3]
    valid_chunks = a_valid.reshape(batch, -1, chunk).swapaxes(0, 1)

    def scan_chunk(best_b, xs):
        rows, rows_valid = xs  # [B, chunk, 3], [B, chunk]
        d2 = jnp.sum((rows[:, :, None, :] - b[:, None, :, :]) ** 2, axis=-1)  # [B, chunk, M]
        to_b = jnp.min(jnp.where(b_valid[:, None, :], d2, jnp.inf), axis=2)
        to_rows = jnp.min(jnp.where(rows_valid[:, :, None], d2, jnp.inf), axis=1)
        return jnp.minimum(best_b, to_rows), to_b

    init = jnp.full(b.shape[:2], jnp.inf, jnp.float32)
    b_to_a, a_to_b = lax.scan(scan_chunk, init, (a_chunks, valid_chunks))
    a_to_b = a_to_b.swapaxes(0, 1).reshape(batch, -1)[:, :n]
    return jnp.sqrt(a_to_b), jnp.sqrt(b_to_a)  # sqrt after the min: it is monotonic


def _masked_mean(x: jax.Array, valid: jax.Array) -> jax.Array:
    count = jnp.sum(valid, axis=-1)
    total = jnp.sum(jnp.where(valid, x, 0.0), axis=-1)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan)


@functools.partial(jax.jit, static_argnames="chunk")
def chamfer_l1(
    a: ArrayLike,
    b: ArrayLike,
    a_valid: ArrayLike | None = None,
    b_valid: ArrayLike | None = None,
    chunk: int = 512,
) -> jax.Array:
    """Chamfer-L1 per cloud pair: a [B, N, 3], b [B, M, 3] (+ optional masks) -> [B].

    NaN for a pair in which either cloud has no valid point (the distance is undefined there).
    """
    a, a_valid = _cloud("a", a, a_valid)
    b, b_valid = _cloud("b", b, b_valid)
    a_to_b, b_to_a = nearest_distances(a, b, a_valid, b_valid, chunk=chunk)
    mean_ab, mean_ba = _masked_mean(a_to_b, a_valid), _masked_mean(b_to_a, b_valid)
    both = jnp.any(a_valid, axis=1) & jnp.any(b_valid, axis=1)
    return jnp.where(both, (mean_ab + mean_ba) / 2, jnp.nan)
