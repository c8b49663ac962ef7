"""Camera geometry: RGB-D to world points, multi-view fusion, boxes from masks, 3D IoU.

Fixed-size point sampling (FPS, voxels) is in `vla3d_jax.point_sampling`.

Conventions, shared by every function here and by the rest of the project:

* Intrinsics `K: [..., 3, 3]` are pinhole `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` in pixels (skew
  is taken to be 0). Pixel (row v, column u) has its centre at image coordinates (u + 0.5, v + 0.5),
  so a principal point at the image centre is `cx = W / 2, cy = H / 2`.
* Extrinsics `cam2world: [..., 4, 4]` map homogeneous camera-frame points into the world frame.
  The camera frame is OpenCV's: x right, y down, z forward along the optical axis.
* Depth is metric z-depth along the optical axis, not distance along the pixel's ray; ray casters
  return ray distances, which `z_depth_from_ray_distance` converts.
* MuJoCo's camera frame (`data.cam_xpos`, `data.cam_xmat`) has x right, y up and looks along -z;
  `cam2world_from_mujoco` and `mujoco_from_cam2world` convert. MuJoCo cameras set a vertical field
  of view (`model.cam_fovy`, degrees) with square pixels: `intrinsics_from_fovy`.
* A masked point set is `points: [..., N, 3]` with `valid: [..., N]` (bool). Invalid entries hold
  zeros that mean nothing: every consumer reads points through the mask.
* A box is an AABB `[..., 6]` = (x_min, y_min, z_min, x_max, y_max, z_max). A box with a max below
  its min is empty (volume 0); an object that is not visible gets the empty box (+inf mins, -inf
  maxs), which has IoU 0 with everything, so it can never pass for a real box.
"""

import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

# MuJoCo camera axes (x right, y up, z backward) -> OpenCV axes (x right, y down, z forward).
_FLIP_YZ = np.array([1.0, -1.0, -1.0], np.float32)


class PointCloud(NamedTuple):
    """A masked point set in the world frame; invalid entries are zero in every field."""

    points: jax.Array  # [..., N, 3] world coordinates, metres
    valid: jax.Array  # [..., N] bool
    rgb: jax.Array | None = None  # [..., N, C] per-point colour
    seg: jax.Array | None = None  # [..., N] int32 object id per point


def check_shape(name: str, x: ArrayLike, expected: Sequence[int | str], batch: bool = True) -> None:
    """Raise a ValueError naming `name` unless the trailing axes of `x` match `expected`.

    An int must match exactly; a str is an axis name that matches any size. Without `batch`, the
    rank must equal len(expected).
    """
    shape = tuple(jnp.shape(x))
    tail = shape[len(shape) - len(expected) :] if len(shape) >= len(expected) else None
    ok = tail is not None and (batch or len(shape) == len(expected))
    ok = ok and all(isinstance(e, str) or e == s for e, s in zip(expected, tail, strict=True))
    if not ok:
        axes = ", ".join(map(str, expected))
        raise ValueError(f"{name} must have shape [{'..., ' if batch else ''}{axes}], got {shape}")


def _floats(*arrays: ArrayLike) -> list[jax.Array]:
    """The arguments as floating arrays (float32, or float64 under jax_enable_x64)."""
    return [jnp.asarray(x, float) for x in arrays]


def _rigid(rotation: jax.Array, translation: jax.Array) -> jax.Array:
    """rotation: [..., 3, 3], translation: [..., 3] -> homogeneous transform [..., 4, 4]."""
    batch = jnp.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    rotation = jnp.broadcast_to(rotation, batch + (3, 3))
    translation = jnp.broadcast_to(translation, batch + (3,))
    top = jnp.concatenate([rotation, translation[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


# --------------------------------------------------------------------------------------- cameras


@functools.partial(jax.jit, static_argnames=("height", "width"))
def intrinsics_from_fovy(fovy_deg: ArrayLike, height: int, width: int) -> jax.Array:
    """K: [..., 3, 3] of a MuJoCo-style camera: vertical fov `fovy_deg: [...]`, square pixels,
    principal point at the image centre."""
    f = 0.5 * height / jnp.tan(jnp.deg2rad(jnp.asarray(fovy_deg, float)) / 2)
    zero, one = jnp.zeros_like(f), jnp.ones_like(f)
    rows = [(f, zero, zero + width / 2), (zero, f, zero + height / 2), (zero, zero, one)]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


@jax.jit
def look_at(eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> jax.Array:
    """cam2world: [..., 4, 4] of a camera at `eye: [..., 3]` looking at `target: [..., 3]`, image
    up towards `up: [..., 3]` (which must not be parallel to the viewing direction)."""
    eye, target, up = _floats(eye, target, up)
    for name, x in (("eye", eye), ("target", target), ("up", up)):
        check_shape(name, x, (3,))
    forward = target - eye
    forward = forward / jnp.linalg.norm(forward, axis=-1, keepdims=True)
    right = jnp.cross(forward, up)
    right = right / jnp.linalg.norm(right, axis=-1, keepdims=True)
    down = jnp.cross(forward, right)
    # Columns of the rotation are the camera's x, y, z axes written in the world frame.
    return _rigid(jnp.stack([right, down, forward], axis=-1), eye)


@jax.jit
def cam2world_from_mujoco(xpos: ArrayLike, xmat: ArrayLike) -> jax.Array:
    """OpenCV cam2world: [..., 4, 4] from MuJoCo's `cam_xpos: [..., 3]` and `cam_xmat: [..., 9]`
    (row-major, as mjData stores it) or `[..., 3, 3]`."""
    xpos, xmat = _floats(xpos, xmat)
    check_shape("xpos", xpos, (3,))
    if xmat.shape[-1:] == (9,):
        xmat = xmat.reshape(xmat.shape[:-1] + (3, 3))
    check_shape("xmat", xmat, (3, 3))
    # Flipping the y and z columns turns MuJoCo's (right, up, backward) axes into OpenCV's.
    return _rigid(xmat * _FLIP_YZ, xpos)


@jax.jit
def mujoco_from_cam2world(cam2world: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """Inverse of `cam2world_from_mujoco`: cam2world [..., 4, 4] -> (xpos [..., 3], xmat [..., 9]).

    `xmat` is row-major like mjData's `cam_xmat`."""
    cam2world = jnp.asarray(cam2world, float)
    check_shape("cam2world", cam2world, (4, 4))
    xmat = cam2world[..., :3, :3] * _FLIP_YZ
    return cam2world[..., :3, 3], xmat.reshape(xmat.shape[:-2] + (9,))


def _pixel_directions(K: jax.Array, height: int, width: int) -> jax.Array:
    """Camera-frame ray through each pixel centre, scaled to z = 1: [..., H, W, 3]."""
    fx, fy = K[..., 0, 0, None, None], K[..., 1, 1, None, None]
    cx, cy = K[..., 0, 2, None, None], K[..., 1, 2, None, None]
    x = (jnp.arange(width, dtype=K.dtype)[None, :] + 0.5 - cx) / fx
    y = (jnp.arange(height, dtype=K.dtype)[:, None] + 0.5 - cy) / fy
    x, y = jnp.broadcast_arrays(x, y)
    return jnp.stack([x, y, jnp.ones_like(x)], axis=-1)


@functools.partial(jax.jit, static_argnames=("height", "width", "normalize"))
def camera_rays(
    K: ArrayLike, cam2world: ArrayLike, height: int, width: int, normalize: bool = True
) -> tuple[jax.Array, jax.Array]:
    """World-frame rays through every pixel centre: origins [..., 3], directions [..., H, W, 3].

    With `normalize` the directions are unit vectors (distance along them is ray distance);
    without, their camera-frame z is 1, so distance along them is z-depth.
    """
    K, cam2world = _floats(K, cam2world)
    check_shape("K", K, (3, 3))
    check_shape("cam2world", cam2world, (4, 4))
    directions = _pixel_directions(K, height, width)
    if normalize:
        directions = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    directions = jnp.einsum("...ij,...hwj->...hwi", cam2world[..., :3, :3], directions)
    return cam2world[..., :3, 3], directions


def _ray_lengths(K: jax.Array, image: jax.Array, name: str) -> jax.Array:
    """Length of the z = 1 ray through each pixel of `image: [..., H, W]`: [..., H, W]."""
    K = jnp.asarray(K, float)
    check_shape("K", K, (3, 3))
    check_shape(name, image, ("H", "W"))
    return jnp.linalg.norm(_pixel_directions(K, *image.shape[-2:]), axis=-1)


@jax.jit
def z_depth_from_ray_distance(distance: ArrayLike, K: ArrayLike) -> jax.Array:
    """Ray distance [..., H, W] -> z-depth [..., H, W]; inf (a miss) stays inf."""
    distance = jnp.asarray(distance, float)
    return distance / _ray_lengths(K, distance, "distance")


@jax.jit
def ray_distance_from_z_depth(depth: ArrayLike, K: ArrayLike) -> jax.Array:
    """z-depth [..., H, W] -> ray distance [..., H, W]."""
    depth = jnp.asarray(depth, float)
    return depth * _ray_lengths(K, depth, "depth")


# ------------------------------------------------------------------------------ lifting, fusion


@jax.jit
def depth_to_points(
    depth: ArrayLike,
    K: ArrayLike,
    cam2world: ArrayLike,
    min_depth: ArrayLike = 0.0,
    max_depth: ArrayLike = jnp.inf,
) -> tuple[jax.Array, jax.Array]:
    """Lift z-depth `depth: [..., H, W]` to world points [..., H*W, 3] and valid [..., H*W].

    A pixel is invalid when its depth is non-finite, <= min_depth or >= max_depth. `K: [..., 3, 3]`
    and `cam2world: [..., 4, 4]` broadcast against the leading axes of `depth`.
    """
    depth, K, cam2world = _floats(depth, K, cam2world)
    check_shape("depth", depth, ("H", "W"))
    check_shape("K", K, (3, 3))
    check_shape("cam2world", cam2world, (4, 4))
    height, width = depth.shape[-2:]
    valid = jnp.isfinite(depth) & (depth > min_depth) & (depth < max_depth)
    z = jnp.where(valid, depth, 0.0)
    points = _pixel_directions(K, height, width) * z[..., None]
    points = jnp.einsum("...ij,...hwj->...hwi", cam2world[..., :3, :3], points)
    points = points + cam2world[..., None, None, :3, 3]
    points = jnp.where(valid[..., None], points, 0.0)
    batch = points.shape[:-3]
    valid = jnp.broadcast_to(valid, batch + (height, width))
    return points.reshape(batch + (height * width, 3)), valid.reshape(batch + (height * width,))


@jax.jit
def project_points(
    points: ArrayLike, K: ArrayLike, cam2world: ArrayLike
) -> tuple[jax.Array, jax.Array]:
    """World points [..., N, 3] -> image coordinates (u, v) [..., N, 2] and z-depth [..., N].

    The pixel holding a point is (row floor(v), column floor(u)); depth <= 0 is behind the camera.
    """
    points, K, cam2world = _floats(points, K, cam2world)
    check_shape("points", points, ("N", 3))
    check_shape("K", K, (3, 3))
    check_shape("cam2world", cam2world, (4, 4))
    # world2cam = [R^T | -R^T t]: contract over R's row index to apply the transpose.
    offset = points - cam2world[..., None, :3, 3]
    cam = jnp.einsum("...ji,...nj->...ni", cam2world[..., :3, :3], offset)
    z = cam[..., 2]
    u = K[..., 0, 0, None] * cam[..., 0] / z + K[..., 0, 2, None]
    v = K[..., 1, 1, None] * cam[..., 1] / z + K[..., 1, 2, None]
    return jnp.stack([u, v], axis=-1), z


@jax.jit
def fuse_views(
    depth: ArrayLike,
    K: ArrayLike,
    cam2world: ArrayLike,
    rgb: ArrayLike | None = None,
    seg: ArrayLike | None = None,
    min_depth: ArrayLike = 0.0,
    max_depth: ArrayLike = jnp.inf,
) -> PointCloud:
    """Lift V views into one world-frame masked set of N = V*H*W points.

    depth: [..., V, H, W]; K: [..., V, 3, 3]; cam2world: [..., V, 4, 4]; optional
    rgb: [..., V, H, W, C] and seg: [..., V, H, W] come along per point.
    """
    depth = jnp.asarray(depth, float)
    check_shape("depth", depth, ("V", "H", "W"))
    points, valid = depth_to_points(depth, K, cam2world, min_depth, max_depth)  # [..., V, HW, 3]
    batch, pixels = points.shape[:-3], depth.shape[:-2] + (-1,)

    def per_point(x: jax.Array, trailing: tuple[int, ...]) -> jax.Array:
        # Views may share one image stack while K / cam2world add batch axes: broadcast to them.
        x = jnp.broadcast_to(x.reshape(pixels + trailing), points.shape[:-1] + trailing)
        x = jnp.where(valid.reshape(valid.shape + (1,) * len(trailing)), x, 0)
        return x.reshape(batch + (-1,) + trailing)

    fields = {}
    if rgb is not None:
        rgb = jnp.asarray(rgb)
        check_shape("rgb", rgb, depth.shape + ("C",), batch=False)
        fields["rgb"] = per_point(rgb, rgb.shape[-1:])
    if seg is not None:
        seg = jnp.asarray(seg)
        check_shape("seg", seg, depth.shape, batch=False)
        fields["seg"] = per_point(seg, ())
    return PointCloud(points.reshape(batch + (-1, 3)), valid.reshape(batch + (-1,)), **fields)


# ------------------------------------------------------------------------------- boxes and IoU


def _boxes_one(
    points: jax.Array, valid: jax.Array, seg: jax.Array, object_ids: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """AABBs of one cloud: points [N, 3], valid [N], seg [N], object_ids [K]."""
    k = object_ids.shape[0]
    match = valid[:, None] & (seg[:, None] == object_ids[None, :])  # [N, K]
    # Segment ops keep memory at O(N) rather than O(N K); unmatched points go to slot K.
    owner = jnp.where(jnp.any(match, axis=-1), jnp.argmax(match, axis=-1), k)
    lo = jax.ops.segment_min(points, owner, k + 1)[:k]  # empty segments give +inf
    hi = jax.ops.segment_max(points, owner, k + 1)[:k]  # and -inf: the empty box
    present = jax.ops.segment_sum(jnp.ones_like(owner), owner, k + 1)[:k] > 0
    return jnp.concatenate([lo, hi], axis=-1), present


@jax.jit
def boxes_from_segmentation(
    points: ArrayLike, valid: ArrayLike, seg: ArrayLike, object_ids: ArrayLike
) -> tuple[jax.Array, jax.Array]:
    """Per-object AABB of the visible points: boxes [..., K, 6] and present [..., K].

    points: [..., N, 3], valid: [..., N], seg: [..., N] (object id per point), object_ids: [K]
    (distinct). An object with no valid point is absent and gets the empty box (+inf, -inf).
    """
    points, valid, seg = jnp.asarray(points, float), jnp.asarray(valid, bool), jnp.asarray(seg)
    object_ids = jnp.asarray(object_ids)
    check_shape("points", points, ("N", 3))
    check_shape("valid", valid, points.shape[:-1], batch=False)
    check_shape("seg", seg, points.shape[:-1], batch=False)
    check_shape("object_ids", object_ids, ("K",), batch=False)
    boxes = _boxes_one
    for _ in range(valid.ndim - 1):
        boxes = jax.vmap(boxes, in_axes=(0, 0, 0, None))
    return boxes(points, valid, seg, object_ids)


def _volume(boxes: jax.Array) -> jax.Array:
    return jnp.prod(jnp.maximum(boxes[..., 3:] - boxes[..., :3], 0.0), axis=-1)


@jax.jit
def box_iou(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """Elementwise 3D IoU of AABBs a [..., 6] and b [..., 6] (broadcast) -> [...].

    Empty or zero-volume boxes give 0, never NaN.
    """
    a, b = _floats(a, b)
    check_shape("a", a, (6,))
    check_shape("b", b, (6,))
    overlap = jnp.minimum(a[..., 3:], b[..., 3:]) - jnp.maximum(a[..., :3], b[..., :3])
    intersection = jnp.prod(jnp.maximum(overlap, 0.0), axis=-1)
    union = _volume(a) + _volume(b) - intersection
    return jnp.where(union > 0, intersection / jnp.where(union > 0, union, 1.0), 0.0)


@jax.jit
def box_iou_matrix(a: ArrayLike, b: ArrayLike) -> jax.Array:
    """Pairwise 3D IoU of a [..., N, 6] against b [..., M, 6] -> [..., N, M]."""
    a, b = _floats(a, b)
    check_shape("a", a, ("N", 6))
    check_shape("b", b, ("M", 6))
    return box_iou(a[..., :, None, :], b[..., None, :, :])


# -------------------------------------------------------------------------------- normalisation


@jax.jit
def normalize_unit_sphere(
    points: ArrayLike,
    mask: ArrayLike,
    reference_points: ArrayLike | None = None,
    reference_mask: ArrayLike | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Centre on the centroid and scale so the farthest point has norm 1.

    points: [..., N, 3], mask: [..., N] -> (normalized [..., N, 3], center [..., 3], scale [...]).
    The centroid and radius come from `reference_points: [..., M, 3]` / `reference_mask: [..., M]`
    when given: pass the union of start and goal clouds to normalise both the same way. Masked-out
    points come back as 0. A reference of one point or none keeps scale 1 rather than divide by 0.
    """
    points, mask = jnp.asarray(points, float), jnp.asarray(mask, bool)
    check_shape("points", points, ("N", 3))
    check_shape("mask", mask, points.shape[:-1], batch=False)
    if (reference_points is None) != (reference_mask is None):
        raise ValueError("reference_points and reference_mask must be given together")
    if reference_points is None:
        reference_points, reference_mask = points, mask
    reference_points = jnp.asarray(reference_points, float)
    reference_mask = jnp.asarray(reference_mask, bool)
    check_shape("reference_points", reference_points, ("M", 3))
    check_shape("reference_mask", reference_mask, reference_points.shape[:-1], batch=False)
    weight = reference_mask[..., None].astype(points.dtype)
    count = jnp.maximum(jnp.sum(weight, axis=-2), 1.0)
    center = jnp.sum(reference_points * weight, axis=-2) / count
    radius = jnp.linalg.norm(reference_points - center[..., None, :], axis=-1)
    radius = jnp.max(jnp.where(reference_mask, radius, 0.0), axis=-1)
    scale = jnp.where(radius > 0, radius, 1.0)
    normalized = (points - center[..., None, :]) / scale[..., None, None]
    return jnp.where(mask[..., None], normalized, 0.0), center, scale


@jax.jit
def denormalize_unit_sphere(
    normalized: ArrayLike, center: ArrayLike, scale: ArrayLike
) -> jax.Array:
    """Inverse of `normalize_unit_sphere`: normalized [..., N, 3] -> points [..., N, 3]."""
    normalized, center, scale = _floats(normalized, center, scale)
    check_shape("normalized", normalized, ("N", 3))
    check_shape("center", center, (3,))
    return normalized * scale[..., None, None] + center[..., None, :]
