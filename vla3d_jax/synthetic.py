"""A tiny analytic scene and an exact pure-JAX ray caster for it, for tests and demos.

The scene is a ground plane z = 0 with axis-aligned boxes on it, so every depth, segment id and
box extent is known in closed form, with no physics to compile. Cameras follow the conventions of
`vla3d_jax.geometry`. Segmentation: 0 is the ground plane and empty space (a miss has depth inf),
each box carries its own id >= 1.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from vla3d_jax.geometry import camera_rays, check_shape

_AMBIENT = 0.3  # share of a surface's colour that does not depend on the viewing angle
_TINY = 1e-12  # stands in for a zero ray component, so slab tests never divide 0 by 0


class BoxScene(NamedTuple):
    """The ground plane z = 0 and B axis-aligned boxes (world frame, metres)."""

    box_min: jax.Array  # [B, 3] lower corner of each box
    box_max: jax.Array  # [B, 3] upper corner of each box
    box_rgb: jax.Array  # [B, 3] colour in [0, 1]
    box_ids: jax.Array  # [B] int32 segmentation id, >= 1
    plane_rgb: jax.Array  # [3] colour of the ground plane


def make_scene(
    box_min: ArrayLike,
    box_max: ArrayLike,
    box_rgb: ArrayLike,
    box_ids: ArrayLike | None = None,
    plane_rgb: ArrayLike = (0.5, 0.5, 0.5),
) -> BoxScene:
    """Validate and pack a scene; `box_ids` default to 1..B. Host-side: arguments are concrete."""
    box_min, box_max, box_rgb = (np.asarray(x, np.float32) for x in (box_min, box_max, box_rgb))
    check_shape("box_min", box_min, ("B", 3), batch=False)
    num = box_min.shape[0]
    box_ids = np.arange(1, num + 1) if box_ids is None else np.asarray(box_ids)
    for name, x, shape in (
        ("box_max", box_max, (num, 3)),
        ("box_rgb", box_rgb, (num, 3)),
        ("box_ids", box_ids, (num,)),
        ("plane_rgb", np.asarray(plane_rgb), (3,)),
    ):
        check_shape(name, x, shape, batch=False)
    if np.any(box_max <= box_min):
        raise ValueError(f"every box needs box_max > box_min, got {box_min=} {box_max=}")
    if np.any(box_ids < 1):
        raise ValueError(f"box_ids must be >= 1 (0 is the ground plane), got {box_ids}")
    return BoxScene(
        *(jnp.asarray(x) for x in (box_min, box_max, box_rgb)),
        jnp.asarray(box_ids, jnp.int32),
        jnp.asarray(plane_rgb, jnp.float32),
    )


def demo_scene() -> BoxScene:
    """Three boxes of different sizes and colours around the origin, ids 1, 2, 3."""
    return make_scene(
        box_min=[[0.10, -0.15, 0.0], [-0.25, 0.05, 0.0], [-0.05, -0.30, 0.0]],
        box_max=[[0.30, 0.05, 0.12], [-0.10, 0.25, 0.20], [0.05, -0.20, 0.06]],
        box_rgb=[[0.9, 0.2, 0.2], [0.2, 0.8, 0.3], [0.2, 0.3, 0.9]],
    )


@functools.partial(jax.jit, static_argnames=("height", "width"))
def render_boxes(
    scene: BoxScene, K: ArrayLike, cam2world: ArrayLike, height: int, width: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Ray-cast the scene: rgb [..., H, W, 3] float, z-depth [..., H, W], seg [..., H, W] int32.

    K: [..., 3, 3], cam2world: [..., 4, 4]. The first surface hit along each pixel-centre ray
    wins; the plane is seen from both sides, a box only from outside. Shading is Lambertian under
    a light at the camera. Misses are black with depth inf and seg 0.
    """
    # Directions with camera-frame z = 1: distance along them is z-depth, no conversion needed.
    origin, direction = camera_rays(K, cam2world, height, width, normalize=False)
    o = origin[..., None, None, None, :]  # [..., 1, 1, 1, 3] against boxes [B, 3]
    d = direction[..., None, :]  # [..., H, W, 1, 3]
    d = jnp.where(jnp.abs(d) < _TINY, _TINY, d)
    # Slab test: the ray is inside the box between its latest entry and earliest exit.
    t_lo, t_hi = (scene.box_min - o) / d, (scene.box_max - o) / d  # [..., H, W, B, 3]
    t_enter = jnp.minimum(t_lo, t_hi)
    near, far = jnp.max(t_enter, axis=-1), jnp.min(jnp.maximum(t_lo, t_hi), axis=-1)
    t_box = jnp.where((near <= far) & (near > 0), near, jnp.inf)  # [..., H, W, B]
    t_plane = -o[..., 0, 2] / d[..., 0, 2]  # [..., H, W]
    t_plane = jnp.where(t_plane > 0, t_plane, jnp.inf)
    t_all = jnp.concatenate([t_plane[..., None], t_box], axis=-1)  # [..., H, W, 1 + B]
    hit = jnp.argmin(t_all, axis=-1)
    depth = jnp.min(t_all, axis=-1)
    missed = ~jnp.isfinite(depth)

    # |cos| between ray and surface normal: the normal of a box face is the axis of the slab the
    # ray entered last, the plane's is z.
    cos_axis = jnp.abs(d[..., 0, :]) / jnp.linalg.norm(d[..., 0, :], axis=-1, keepdims=True)
    plane_axis = jnp.full(t_plane.shape + (1,), 2)
    face_axis = jnp.concatenate([plane_axis, jnp.argmax(t_enter, axis=-1)], axis=-1)
    face_axis = jnp.take_along_axis(face_axis, hit[..., None], axis=-1)
    cos = jnp.take_along_axis(cos_axis, face_axis, axis=-1)  # [..., H, W, 1]
    colours = jnp.concatenate([scene.plane_rgb[None], scene.box_rgb], axis=0)
    rgb = colours[hit] * (_AMBIENT + (1.0 - _AMBIENT) * cos)
    rgb = jnp.where(missed[..., None], 0.0, rgb)
    ids = jnp.concatenate([jnp.zeros(1, jnp.int32), scene.box_ids], axis=0)
    seg = jnp.where(missed, 0, ids[hit])
    return rgb, depth, seg


# Named colours for synthetic objects, so that grounding prompts can name what they ask about.
PALETTE = {
    "red": (0.85, 0.15, 0.15),
    "green": (0.20, 0.70, 0.25),
    "blue": (0.15, 0.30, 0.85),
    "yellow": (0.90, 0.80, 0.15),
    "purple": (0.55, 0.25, 0.70),
    "orange": (0.95, 0.50, 0.10),
    "cyan": (0.15, 0.75, 0.80),
    "pink": (0.95, 0.55, 0.70),
}


def random_scenes(
    rng: np.random.Generator,
    num_scenes: int,
    boxes_per_scene: int,
    extent: float = 0.3,
    size_range: tuple[float, float] = (0.04, 0.12),
    height_range: tuple[float, float] = (0.03, 0.15),
) -> tuple[BoxScene, list[list[str]]]:
    """Random tabletop scenes stacked on a leading axis, and each box's colour name per scene.

    Boxes stand on the plane inside [-extent, extent]^2, one per cell of a grid so that they never
    overlap; colours are distinct within a scene. Host-side and deterministic for `rng`.
    """
    grid = int(np.ceil(np.sqrt(boxes_per_scene)))
    if boxes_per_scene > len(PALETTE):
        raise ValueError(f"boxes_per_scene={boxes_per_scene} exceeds the {len(PALETTE)} colours")
    cell = 2 * extent / grid
    if size_range[1] >= cell:
        raise ValueError(f"size_range {size_range} does not fit grid cells of {cell:.3f} m")
    names, colours = list(PALETTE), np.asarray(list(PALETTE.values()), np.float32)
    scenes, scene_names = [], []
    for _ in range(num_scenes):
        cells = rng.choice(grid * grid, boxes_per_scene, replace=False)
        size = rng.uniform(*size_range, (boxes_per_scene, 2))
        height = rng.uniform(*height_range, (boxes_per_scene, 1))
        # Centre each box at a random spot of its cell that keeps it inside the cell.
        corner = np.stack([cells % grid, cells // grid], axis=-1) * cell - extent
        centre = corner + size / 2 + rng.uniform(0, 1, (boxes_per_scene, 2)) * (cell - size)
        lo = np.concatenate([centre - size / 2, np.zeros((boxes_per_scene, 1))], axis=-1)
        hi = np.concatenate([centre + size / 2, height], axis=-1)
        pick = rng.choice(len(names), boxes_per_scene, replace=False)
        scenes.append(make_scene(lo, hi, colours[pick]))
        scene_names.append([names[i] for i in pick])
    return jax.tree.map(lambda *xs: jnp.stack(xs), *scenes), scene_names
