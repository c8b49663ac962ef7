"""Fixed-size point sampling from masked point sets: farthest-point and voxel down-sampling.

Both samplers return a `Subsample` of static size S with the number of real picks, so a cloud with
too few points is reported rather than padded with zeros: its extra slots repeat real picks and
are flagged invalid. Masked point sets follow the conventions of `vla3d_jax.geometry`.
"""

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from vla3d_jax.geometry import check_shape


class Subsample(NamedTuple):
    """A fixed-size selection from a masked set. Slots past `count` repeat earlier real picks."""

    indices: jax.Array  # [..., S] int32 indices into the source set's N axis
    valid: jax.Array  # [..., S] bool, True for the first `count` slots
    count: jax.Array  # [...] int32 distinct picks: min(S, available)
    available: jax.Array  # [...] int32 candidates: valid points (FPS) or occupied voxels


def _vmap_leading(fn: Callable, num_leading: int, in_axes: tuple) -> Callable:
    """vmap `fn` over `num_leading` leading axes of the arguments whose in_axes entry is 0."""
    for _ in range(num_leading):
        fn = jax.vmap(fn, in_axes=in_axes)
    return fn


def _spread(picks: jax.Array, available: jax.Array, num_samples: int) -> Subsample:
    """A Subsample from `picks: [S]`, of which the first min(S, available) are real; the slots
    after them cycle over those."""
    count = jnp.minimum(available, num_samples).astype(jnp.int32)
    slot = jnp.arange(num_samples)
    indices = picks[slot % jnp.maximum(count, 1)]
    # With no candidate at all there is nothing to repeat: index 0, flagged invalid.
    indices = jnp.where(count > 0, indices, 0).astype(jnp.int32)
    return Subsample(indices, slot < count, count, available.astype(jnp.int32))


def _fps_one(points: jax.Array, valid: jax.Array, start: jax.Array, num_samples: int) -> Subsample:
    """FPS on one cloud: points [N, 3], valid [N], start [] (a valid index)."""

    def step(i, carry):
        picks, nearest = carry
        d2 = jnp.sum(jnp.square(points - points[picks[i - 1]]), axis=-1)
        nearest = jnp.minimum(nearest, d2)
        # Once every valid point is taken all distances are 0 and argmax repeats a valid pick.
        return picks.at[i].set(jnp.argmax(jnp.where(valid, nearest, -1.0))), nearest

    picks = jnp.zeros(num_samples, jnp.int32).at[0].set(start)
    init = (picks, jnp.full(points.shape[:1], jnp.inf, points.dtype))
    picks, _ = jax.lax.fori_loop(1, num_samples, step, init)
    return _spread(picks, jnp.sum(valid), num_samples)


@functools.partial(jax.jit, static_argnames=("num_samples",))
def farthest_point_sampling(
    points: ArrayLike, valid: ArrayLike, num_samples: int, rng: jax.Array | None = None
) -> Subsample:
    """Farthest-point sampling of `num_samples` indices from points [..., N, 3], valid [..., N].

    Starts at the first valid point, or at a uniformly random valid point per cloud given `rng`.
    Each later pick is the valid point farthest from its nearest pick (ties: lowest index). With
    fewer valid points than `num_samples`, all are picked and the remaining slots repeat them.
    """
    points, valid = jnp.asarray(points, float), jnp.asarray(valid, bool)
    check_shape("points", points, ("N", 3))
    check_shape("valid", valid, points.shape[:-1], batch=False)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    batch = valid.shape[:-1]
    if rng is None:
        start = jnp.argmax(valid, axis=-1)
    else:
        noise = jax.random.uniform(rng, valid.shape)
        start = jnp.argmax(jnp.where(valid, noise, -1.0), axis=-1)
    fps = functools.partial(_fps_one, num_samples=num_samples)
    return _vmap_leading(fps, len(batch), (0, 0, 0))(points, valid, start.astype(jnp.int32))


def _voxel_one(
    points: jax.Array, valid: jax.Array, offset: jax.Array, voxel_size: jax.Array, num_samples: int
) -> Subsample:
    """Voxel down-sampling of one cloud: points [N, 3], valid [N], grid offset [3]."""
    n = points.shape[0]
    cell = jnp.floor((points - offset) / voxel_size)
    cell = jnp.where(valid[:, None], cell, 0).astype(jnp.int32)
    # Sort by (valid first, then voxel): each occupied voxel becomes one contiguous run.
    order = jnp.lexsort((cell[:, 2], cell[:, 1], cell[:, 0], ~valid))
    key = jnp.concatenate([(~valid)[:, None].astype(jnp.int32), cell], axis=-1)[order]
    starts = jnp.concatenate([jnp.ones(1, bool), jnp.any(key[1:] != key[:-1], axis=-1)])
    voxel = jnp.zeros(n, jnp.int32).at[order].set(jnp.cumsum(starts) - 1)
    available = jnp.sum(starts & valid[order])
    # The representative is the valid point nearest its voxel's centroid (ties: lowest index),
    # so picks are not biased towards one corner of each voxel.
    weight = valid.astype(points.dtype)
    total = jax.ops.segment_sum(points * weight[:, None], voxel, n)
    centroid = total / jnp.maximum(jax.ops.segment_sum(weight, voxel, n), 1.0)[:, None]
    d2 = jnp.where(valid, jnp.sum(jnp.square(points - centroid[voxel]), axis=-1), jnp.inf)
    nearest = valid & (d2 <= jax.ops.segment_min(d2, voxel, n)[voxel])
    rep = jax.ops.segment_min(jnp.where(nearest, jnp.arange(n), n), voxel, n)
    # More occupied voxels than slots: take voxels at an even stride through the sorted order.
    # Otherwise slot i takes voxel i; `_spread` then cycles over the `available` real ones.
    slot = jnp.arange(num_samples)
    stride = jnp.floor(slot * (available / num_samples)).astype(jnp.int32)
    picks = jnp.take(rep, jnp.where(available > num_samples, stride, slot), mode="clip")
    return _spread(picks, available, num_samples)


@functools.partial(jax.jit, static_argnames=("num_samples",))
def voxel_downsample(
    points: ArrayLike,
    valid: ArrayLike,
    voxel_size: ArrayLike,
    num_samples: int,
    rng: jax.Array | None = None,
) -> Subsample:
    """One point per occupied voxel of edge `voxel_size` (> 0), in `num_samples` fixed slots.

    points: [..., N, 3], valid: [..., N]. Voxels form a world-aligned grid (cell =
    floor((p - offset) / size)) and are ordered lexicographically by cell. Each is represented by
    its valid point nearest the voxel centroid. `available` counts occupied voxels: above
    `num_samples`, an even stride of them is kept; below, the slots past `count` repeat real
    picks. The grid's offset is 0, or given `rng` uniformly random in [0, voxel_size) per axis
    and cloud (training: another subset of the same surface each time); like farthest-point
    sampling's random start, it never picks an invalid point.
    """
    points, valid = jnp.asarray(points, float), jnp.asarray(valid, bool)
    voxel_size = jnp.asarray(voxel_size, points.dtype)
    check_shape("points", points, ("N", 3))
    check_shape("valid", valid, points.shape[:-1], batch=False)
    check_shape("voxel_size", voxel_size, (), batch=False)
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    batch = valid.shape[:-1]
    if rng is None:
        offset = jnp.zeros(batch + (3,), points.dtype)
    else:
        offset = jax.random.uniform(rng, batch + (3,), points.dtype) * voxel_size
    voxel = functools.partial(_voxel_one, num_samples=num_samples)
    return _vmap_leading(voxel, len(batch), (0, 0, 0, None))(points, valid, offset, voxel_size)


@jax.jit
def gather_points(values: ArrayLike, indices: ArrayLike) -> jax.Array:
    """Per-point values [..., N, *F] at sample indices [..., S] -> [..., S, *F]."""
    values, indices = jnp.asarray(values), jnp.asarray(indices)
    check_shape("indices", indices, values.shape[: indices.ndim - 1] + ("S",), batch=False)
    trailing = values.ndim - indices.ndim
    expanded = indices.reshape(indices.shape + (1,) * trailing)
    return jnp.take_along_axis(values, expanded, axis=indices.ndim - 1)
