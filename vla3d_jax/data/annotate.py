"""3D annotation of an episode: fused world-frame point clouds at a fixed size, per-object 3D boxes
from segmentation, the goal (final state) image / depth / cloud, and keyframe actions.

    ann = annotate(episode, AnnotateConfig(num_points=2048), seed=0)
    ann.points[0], ann.boxes[-1], ann.keyframes

Clouds keep only points inside the workspace bounds (the `<loc>` bounds: the table top and what
stands on it) and are reduced to `num_points` by farthest-point sampling, which never pads with
fake points: with fewer valid points than `num_points` the extra slots repeat real ones and are
marked invalid (`points_valid`). Boxes use every lifted point of an object inside the bounds,
before sampling, so they are as tight as the views allow.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax.data.schema import Episode
from vla3d_jax.geometry import boxes_from_segmentation, fuse_views
from vla3d_jax.point_sampling import farthest_point_sampling
from vla3d_jax.tokens import BoxBounds


@dataclasses.dataclass(frozen=True)
class AnnotateConfig:
    """How episodes are annotated."""

    num_points: int = 2048  # points per fused cloud (farthest-point sampling)
    bounds: BoxBounds = BoxBounds()  # workspace kept in clouds and quantised by <loc> tokens
    stop_speed: float = 0.02  # m/s: the ee counts as stopped below this speed
    min_move_steps: int = 3  # a stop counts only after this many moving steps
    max_keyframes: int = 10  # keyframes kept per episode (the last always)

    def __post_init__(self):
        if self.num_points < 1:
            raise ValueError(f"AnnotateConfig.num_points must be >= 1, got {self.num_points}")
        if self.max_keyframes < 1:
            raise ValueError(f"AnnotateConfig.max_keyframes must be >= 1, got {self.max_keyframes}")


@dataclasses.dataclass(frozen=True)
class Annotation:
    """3D annotations of one episode (numpy). Frame axes index `Episode.frame_steps`."""

    points: np.ndarray  # float32 [F, N, 3] world-frame cloud of every frame
    colors: np.ndarray  # uint8 [F, N, 3]
    point_seg: np.ndarray  # int32 [F, N] object id of each point (0 = background)
    points_valid: np.ndarray  # bool [F, N] False for slots that repeat a real point
    object_ids: np.ndarray  # int32 [K] segment ids of `Episode.objects` (in that order)
    boxes: np.ndarray  # float32 [F, K, 6] AABB (min xyz, max xyz) of each object per frame
    box_present: np.ndarray  # bool [F, K] whether the object was seen in that frame
    keyframes: np.ndarray  # int32 [M] step indices of keyframes (ascending, last = final step)
    key_actions: np.ndarray  # float32 [M, 7] ee pose reached at each keyframe + gripper command

    @property
    def goal_frame(self) -> int:
        """The frame showing the final state: the goal of goal generation."""
        return self.points.shape[0] - 1


# Episodes differ in length; their frames are padded to a multiple of this (repeating the last
# frame, whose results are dropped) so that the jitted programs compile once per bucket, not
# once per episode length.
FRAME_BUCKET = 8


@functools.partial(jax.jit, static_argnames=("num_points",))
def _clouds(depth, K, c2w, rgb, seg, lo, hi, rng, object_ids, num_points: int):
    """Fused clouds and boxes of F frames; see `annotate`."""
    cloud = fuse_views(depth, K, c2w, rgb=rgb, seg=seg)  # [F, V*H*W]
    inside = cloud.valid & jnp.all((cloud.points >= lo) & (cloud.points <= hi), axis=-1)
    # With JAX's default (partitionable) threefry the first keys of a split do not depend on its
    # count, so the real frames get the keys of `split(rng, num_frames)` whatever the padding.
    rngs = jax.random.split(rng, depth.shape[0])
    sub = jax.vmap(lambda p, v, r: farthest_point_sampling(p, v, num_points, r))(
        cloud.points, inside, rngs
    )

    def take(x):  # gather the sampled points' fields: x [F, M, ...] -> [F, N, ...]
        idx = sub.indices.reshape(sub.indices.shape + (1,) * (x.ndim - 2))
        return jnp.take_along_axis(x, idx, axis=1)

    boxes = boxes_from_segmentation(cloud.points, inside, cloud.seg, object_ids)
    return take(cloud.points), take(cloud.rgb), take(cloud.seg), sub.valid, boxes


def _pad_frames(x: np.ndarray, frames: int) -> np.ndarray:
    """x [F, ...] -> [frames, ...], the last frame repeated."""
    return np.concatenate([x, np.repeat(x[-1:], frames - x.shape[0], axis=0)])


def keyframes(actions: np.ndarray, proprio: np.ndarray, cfg: AnnotateConfig, hz: float):
    """Keyframe steps of an episode: where the gripper command changes and where the
    end-effector comes to rest after moving; the final step always closes the list.

    actions: [T, 7]; proprio: [T, P] whose first 7 entries are the ee pose as an absolute action
    (the envs_mjx layout; real readers write the same). Returns int32 [M], ascending.
    """
    steps = actions.shape[0]
    grip = actions[:, 6] > 0.5
    change = np.flatnonzero(grip[1:] != grip[:-1]) + 1  # first step with the new command
    speed = np.linalg.norm(np.diff(proprio[:, :3], axis=0), axis=-1) * hz  # [T - 1]
    moving = speed >= cfg.stop_speed
    stops, run = [], 0
    for t, m in enumerate(moving):
        if m:
            run += 1
        elif run >= cfg.min_move_steps:
            stops.append(t)  # at rest at step t after `run` moving steps
            run = 0
        else:
            run = 0
    keys = sorted({int(t) for t in (*change, *stops) if 0 < t < steps - 1} | {steps - 1})
    if len(keys) > cfg.max_keyframes:  # keep the last ones: they end at the goal
        keys = keys[-cfg.max_keyframes :]
    return np.asarray(keys, np.int32)


def annotate(ep: Episode, cfg: AnnotateConfig = AnnotateConfig(), seed: int = 0) -> Annotation:
    """Annotate one validated episode (see the module docstring). Deterministic for a seed."""
    if ep.seg is None:
        raise ValueError(
            f"episode {ep.episode_id!r}: annotate needs segmentation for 3D boxes; this source "
            "has none (annotate real recordings with a segmenter first)"
        )
    object_ids = np.array([o.segment_id for o in ep.objects], np.int32)
    if (object_ids < 0).any():
        missing = [o.name for o in ep.objects if o.segment_id < 0]
        raise ValueError(f"episode {ep.episode_id!r}: objects without a segment id: {missing}")
    lo, hi = np.asarray(cfg.bounds.lo, np.float32), np.asarray(cfg.bounds.hi, np.float32)
    frames = ep.num_frames
    padded = -(-frames // FRAME_BUCKET) * FRAME_BUCKET
    views = [_pad_frames(x, padded) for x in (ep.depth, ep.intrinsics, ep.cam2world, ep.rgb)]
    seg = _pad_frames(ep.seg, padded)
    out = _clouds(*views, seg, lo, hi, jax.random.key(seed), object_ids, cfg.num_points)
    points, colors, seg, valid, (boxes, present) = jax.tree.map(
        lambda x: np.asarray(x)[:frames], out
    )
    keys = keyframes(ep.actions, ep.proprio, cfg, ep.control_hz)
    key_actions = np.concatenate([ep.proprio[keys, :6], ep.actions[keys, 6:7]], axis=-1)
    return Annotation(
        points=np.asarray(points, np.float32),
        colors=np.asarray(colors, np.uint8),
        point_seg=np.asarray(seg, np.int32),
        points_valid=np.asarray(valid, bool),
        object_ids=object_ids,
        boxes=np.asarray(boxes, np.float32),
        box_present=np.asarray(present, bool),
        keyframes=keys,
        key_actions=key_actions.astype(np.float32),
    )
