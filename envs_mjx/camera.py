"""Batched pure-JAX RGB-D-segmentation camera: a ray caster with `mujoco.mjx.ray`'s tests.

One ray per pixel centre, cast against every geom the camera can see, gives the hit distance,
geom id and surface normal; from those come metric z-depth, segmentation and RGB (the geom's
colour under Lambertian shading from one directional light plus ambient). Everything is pure JAX:
it jits, vmaps over worlds and lowers for CPU, GPU and TPU. Outputs follow `vla3d_jax.geometry`.

    camera = CameraConfig(cameras=("front", "wrist")).create(mj_model)
    render = jax.jit(functools.partial(render_batch, camera, mjx_model))
    out = render(data)  # rgb [B, V, H, W, 3] uint8, depth, seg [B, V, H, W], K, cam2world

Three casters (`CameraConfig.backend`; "auto", the default, picks "fused" on CPU and "flat"
elsewhere), tested to agree (identical segmentation):

* "fused": mjx.ray's intersection tests, rewritten to run one geom at a time over a
  whole tile of pixels as flat arrays (XLA fuses them into vectorised loops), with each geom
  skipped (`lax.cond`) in tiles its bounding sphere misses, so a pixel pays for the geoms near it
  rather than for the scene. Meshes get their face normals. The skip needs an unbatched world:
  under `jax.vmap` the cond becomes a select that computes every geom. On CPU, `render_batch`
  (one world after another) is about 4x faster than vmapping `render`, and over 10x faster than
  "mjx" on the test scene.
* "flat": the same tests with nothing culled, whole views at once: per geom type, every pixel
  against all its geoms as one elementwise [pixels, geoms] program reduced to the nearest hit
  (one variadic `lax.reduce`), which XLA fuses into one kernel on a GPU, where the scan reads
  and writes the running result once per geom; normals only for each pixel's nearest geom.
* "mjx": `mjx.ray` vmapped over pixels, the reference. It cannot say which mesh triangle it hit,
  so meshes are shaded as if they faced the camera.

What it sees, and what it does not:

* Geoms in the groups of `CameraConfig.geomgroup` (MuJoCo's default: 0, 1, 2) whose colour alpha
  is not 0, fixed at `create`. Like `mjx.ray`, it never hits cylinders, height fields, SDFs or
  flexes: a visible geom of those types is an error at `create` (make it a capsule, box or mesh,
  move it to a hidden group, or set `hide_unsupported`). Meshes cost one ray test per triangle:
  keep visible meshes low-poly.
* Colour: the geom's rgba, or its material's when the geom has a material and its own rgba is
  MuJoCo's default (0.5, 0.5, 0.5, 1) -- MuJoCo's own rule. Textures, specular light, shadows and
  transparency are not modelled. Colours can be replaced per call (`rgba=`), e.g. for lights that
  change colour with state or randomised object colours; visibility stays as created.
* No near plane: a camera inside a geom sees that geom from inside. Mount cameras outside
  geometry, or hide a housing through its group.
* Misses: depth inf, seg 0, RGB `CameraConfig.background` (as in `vla3d_jax.synthetic`).
"""

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.spatial.transform import Rotation
from mujoco import mjx

from envs_mjx import raycast
from vla3d_jax.geometry import cam2world_from_mujoco, camera_rays, check_shape, intrinsics_from_fovy

_G = mujoco.mjtGeom
# Geom types mjx.ray intersects; any other visible type is never hit.
_RAY_TYPES = frozenset(
    int(t)
    for t in (
        _G.mjGEOM_PLANE,
        _G.mjGEOM_SPHERE,
        _G.mjGEOM_CAPSULE,
        _G.mjGEOM_ELLIPSOID,
        _G.mjGEOM_BOX,
        _G.mjGEOM_MESH,
    )
)
_DEFAULT_GEOM_RGBA = (0.5, 0.5, 0.5, 1.0)  # MuJoCo's default geom rgba: the material's wins
BACKENDS = ("auto", "fused", "flat", "mjx")


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    cameras: tuple[str, ...] = ("front", "wrist")  # MuJoCo camera names, one view each
    height: int = 128  # image rows
    width: int = 128  # image columns
    geomgroup: tuple[int, ...] = (1, 1, 1, 0, 0, 0)  # geom groups shown (MuJoCo's default)
    light_dir: tuple[float, float, float] = (0.3, 0.5, -1.0)  # world direction the light travels
    ambient: float = 0.35  # brightness of a surface facing away from the light
    diffuse: float = 0.65  # added brightness of a surface facing the light squarely
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)  # RGB of pixels that hit nothing
    jitter_pos: float = 0.01  # sample_jitter: max camera offset per axis, metres
    jitter_rot_deg: float = 2.0  # sample_jitter: max rotation per axis (rotation vector), degrees
    hide_unsupported: bool = False  # hide visible cylinders etc. instead of raising
    # "auto": "fused" on CPU, "flat" on accelerators; "fused": our per-geom tests over culled
    # image tiles (a scan over geoms); "flat": the same tests of every geom of a type at once,
    # whole views at once, reduced to the nearest hit (fuses on a GPU); "mjx": mjx.ray per pixel
    backend: str = "auto"
    tile: int = 16  # side of the square pixel tiles geoms are culled against; 0: whole views

    def __post_init__(self):
        if isinstance(self.cameras, str) or not self.cameras:
            raise ValueError(f"cameras must be a non-empty tuple of names, got {self.cameras!r}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras has repeated names: {self.cameras}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"height and width must be >= 1, got {self.height}x{self.width}")
        if len(self.geomgroup) != mujoco.mjNGROUP:
            raise ValueError(f"geomgroup needs {mujoco.mjNGROUP} flags, got {self.geomgroup}")
        if len(self.light_dir) != 3 or not np.linalg.norm(self.light_dir) > 0:
            raise ValueError(f"light_dir must be a non-zero 3-vector, got {self.light_dir}")
        if self.ambient < 0 or self.diffuse < 0:
            raise ValueError(
                f"ambient and diffuse must be >= 0, got {self.ambient}, {self.diffuse}"
            )
        if len(self.background) != 3:
            raise ValueError(f"background must be an RGB triple, got {self.background}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.tile < 0:
            raise ValueError(f"tile must be >= 0 (0: one tile per view), got {self.tile}")
        if self.jitter_pos < 0 or self.jitter_rot_deg < 0:
            raise ValueError(
                f"jitter_pos and jitter_rot_deg must be >= 0, got "
                f"{self.jitter_pos}, {self.jitter_rot_deg}"
            )

    def create(self, model: mujoco.MjModel, geom_segment: Sequence[int] | None = None) -> "Camera":
        """The camera for `model`; `geom_segment: [ngeom]` maps geom id -> segment id (>= 0).

        By default each geom is its own segment, `geom id + 1`, so 0 means "hit nothing";
        `body_segments` builds per-object maps.
        """
        return Camera.create(self, model, geom_segment)


@dataclasses.dataclass(frozen=True, eq=False)  # hashed by identity: usable as a static argument
class Camera:
    """Per-model constants of a CameraConfig, computed once on the host. Build with `create`."""

    cfg: CameraConfig
    cam_ids: np.ndarray  # [V] MuJoCo camera ids
    K: np.ndarray  # [V, 3, 3] intrinsics
    directions: np.ndarray  # [V, H, W, 3] camera-frame pixel rays with z = 1 (OpenCV axes)
    tile_directions: np.ndarray  # [V, T, 3, P] the same rays by tile, padded to whole tiles
    tile_bounds: np.ndarray  # [V, T, 4] each tile's x0, x1, y0, y1 edges on the z = 1 plane
    geom_rgba: np.ndarray  # [ngeom, 4] colour each geom renders with by default
    geom_segment: np.ndarray  # [ngeom] int32 segment id of each geom
    geom_type: np.ndarray  # [ngeom] mjtGeom of each geom
    visible: np.ndarray  # [ngeom] bool: geoms the rays can hit
    triangles: dict[int, np.ndarray]  # visible mesh geom id -> [T, 3, 3] vertices, geom frame

    @classmethod
    def create(
        cls, cfg: CameraConfig, model: mujoco.MjModel, geom_segment: Sequence[int] | None = None
    ) -> "Camera":
        if not isinstance(model, mujoco.MjModel):
            raise TypeError(f"Camera.create needs a mujoco.MjModel, got {type(model).__name__}")
        cam_ids = []
        for name in cfg.cameras:
            cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cam < 0:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"camera {name!r} is not in the model; it has {names}")
            if model.cam_projection[cam] != mujoco.mjtProjection.mjPROJ_PERSPECTIVE:
                raise ValueError(f"camera {name!r} is orthographic; only perspective is supported")
            if np.any(model.cam_sensorsize[cam] > 0):
                raise ValueError(
                    f"camera {name!r} sets sensorsize/focal; only fovy cameras are supported"
                )
            cam_ids.append(cam)
        cam_ids = np.asarray(cam_ids, np.int32)
        K = np.asarray(intrinsics_from_fovy(model.cam_fovy[cam_ids], cfg.height, cfg.width))
        _, directions = camera_rays(K, np.eye(4), cfg.height, cfg.width, normalize=False)

        rgba = np.array(model.geom_rgba, np.float32)
        matid = model.geom_matid
        use_mat = (matid >= 0) & np.all(np.isclose(rgba, _DEFAULT_GEOM_RGBA), axis=-1)
        rgba[use_mat] = model.mat_rgba[matid[use_mat]]
        groups = np.clip(model.geom_group, 0, mujoco.mjNGROUP - 1)
        visible = np.asarray(cfg.geomgroup, bool)[groups] & (rgba[:, 3] > 0)
        unsupported = visible & ~np.isin(model.geom_type, list(_RAY_TYPES))
        if np.any(unsupported):
            if not cfg.hide_unsupported:
                bad = [
                    f"{model.geom(i).name or f'geom {i}'} "
                    f"({mujoco.mjtGeom(model.geom_type[i]).name})"
                    for i in np.flatnonzero(unsupported)
                ]
                raise ValueError(
                    f"visible geoms the ray caster cannot hit: {', '.join(bad)}. Use a capsule, "
                    "box or mesh, move them to a hidden group, or set hide_unsupported=True"
                )
            visible &= ~unsupported

        if geom_segment is None:
            geom_segment = np.arange(1, model.ngeom + 1)
        geom_segment = np.asarray(geom_segment)
        check_shape("geom_segment", geom_segment, (model.ngeom,), batch=False)
        if geom_segment.dtype.kind not in "iu" or np.any(geom_segment < 0):
            raise ValueError(f"geom_segment must hold integers >= 0, got {geom_segment}")
        triangles = {}
        for g in np.flatnonzero(visible & (model.geom_type == _G.mjGEOM_MESH)):
            mesh = model.geom_dataid[g]
            vert = model.mesh_vert[model.mesh_vertadr[mesh] :][: model.mesh_vertnum[mesh]]
            face = model.mesh_face[model.mesh_faceadr[mesh] :][: model.mesh_facenum[mesh]]
            triangles[int(g)] = np.asarray(vert[face], np.float32)
        return cls(
            cfg=cfg,
            cam_ids=cam_ids,
            K=K.astype(np.float32),
            directions=np.asarray(directions, np.float32),
            **_tiles(K, cfg),
            geom_rgba=rgba,
            geom_segment=geom_segment.astype(np.int32),
            geom_type=np.array(model.geom_type),
            visible=visible,
            triangles=triangles,
        )

    @property
    def num_views(self) -> int:
        return len(self.cam_ids)


def _tiles(K: np.ndarray, cfg: CameraConfig) -> dict[str, np.ndarray]:
    """Pixel rays grouped by square tile (the image padded to whole tiles) and tile edges."""
    th, tw = (cfg.tile, cfg.tile) if cfg.tile else (cfg.height, cfg.width)
    ny, nx = -(-cfg.height // th), -(-cfg.width // tw)
    _, rays = camera_rays(K, np.eye(4), ny * th, nx * tw, normalize=False)  # [V, Hp, Wp, 3]
    rays = np.asarray(rays, np.float32).reshape(len(K), ny, th, nx, tw, 3)
    rays = rays.transpose(0, 1, 3, 5, 2, 4).reshape(len(K), ny * nx, 3, th * tw)
    u, v = np.arange(nx + 1) * tw, np.arange(ny + 1) * th  # tile edges in pixels
    x = (u - K[:, None, 0, 2]) / K[:, None, 0, 0]  # [V, nx + 1]
    y = (v - K[:, None, 1, 2]) / K[:, None, 1, 1]  # [V, ny + 1]
    bounds = np.stack(
        np.broadcast_arrays(x[:, None, :-1], x[:, None, 1:], y[:, :-1, None], y[:, 1:, None]), -1
    )
    return {"tile_directions": rays, "tile_bounds": bounds.reshape(len(K), -1, 4)}


def body_segments(model: mujoco.MjModel, bodies: Mapping[str, int] | None = None) -> np.ndarray:
    """geom id -> segment id [ngeom] int32, by body.

    Without `bodies`, each geom gets its body id (geoms of the world body get 0, like the ground
    in `vla3d_jax.synthetic`). With `bodies` (body name -> id >= 1), each geom gets the id of its
    nearest named ancestor body (itself included), so an object's child bodies (a drawer's
    handle) share its id; geoms with no named ancestor get 0.
    """
    if bodies is None:
        return np.array(model.geom_bodyid, np.int32)
    body_seg = np.full(model.nbody, -1, np.int64)
    for name, seg in bodies.items():
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if body < 0:
            raise ValueError(f"body {name!r} (in bodies) is not in the model")
        if seg < 1:
            raise ValueError(
                f"segment id of body {name!r} must be >= 1 (0 is background), got {seg}"
            )
        body_seg[body] = seg
    for body in range(1, model.nbody):  # parents precede children in MuJoCo's body order
        if body_seg[body] < 0:
            body_seg[body] = body_seg[model.body_parentid[body]]
    return np.maximum(body_seg, 0)[model.geom_bodyid].astype(np.int32)


def sample_jitter(camera: Camera, rng: jax.Array) -> jax.Array:
    """Small random camera-frame rigid perturbations [V, 4, 4] for domain randomisation.

    Offsets are uniform in +-`jitter_pos` per axis, rotations have a rotation vector uniform in
    +-`jitter_rot_deg` per axis. Sample once per episode (keep it in the env state) and pass it to
    every `render` call, so a world's cameras hold still within the episode.
    """
    cfg, views = camera.cfg, camera.num_views
    k_pos, k_rot = jax.random.split(rng)
    offset = jax.random.uniform(k_pos, (views, 3), minval=-1.0, maxval=1.0) * cfg.jitter_pos
    rotvec = jax.random.uniform(k_rot, (views, 3), minval=-1.0, maxval=1.0)
    rotation = Rotation.from_rotvec(rotvec * np.deg2rad(cfg.jitter_rot_deg)).as_matrix()
    top = jnp.concatenate([rotation, offset[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), (views, 1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


# ---------------------------------------------------------------------------------- rendering


def render(
    camera: Camera,
    m: mjx.Model,
    d: mjx.Data,
    rgba: jax.Array | None = None,
    jitter: jax.Array | None = None,
) -> dict[str, jax.Array]:
    """Render every view of one world. Pure and jit-able; for many worlds use `render_batch`
    (on CPU much faster than `jax.vmap(render)`, which disables per-tile culling).

    Args:
      camera: from `CameraConfig.create` for the model `m` was put from.
      m, d: MJX model and data (positions from `mjx.forward` / `mjx.kinematics` / `mjx.step`).
      rgba: optional [ngeom, 3] or [ngeom, 4] colours replacing `camera.geom_rgba` (alpha unused).
      jitter: optional [V, 4, 4] camera-frame perturbations from `sample_jitter`.

    Returns a dict (V views in `camera.cfg.cameras` order):
      rgb [V, H, W, 3] uint8 (uint8 keeps datasets 4x smaller than float32), depth [V, H, W]
      float32 metric z-depth (inf on a miss), seg [V, H, W] int32 (0 on a miss), K [V, 3, 3] and
      cam2world [V, 4, 4] float32 in the `vla3d_jax.geometry` convention (jitter included).
    """
    cfg, views = camera.cfg, camera.num_views
    rgba = camera.geom_rgba if rgba is None else rgba
    ngeom = len(camera.geom_rgba)
    if jnp.ndim(rgba) != 2 or jnp.shape(rgba)[0] != ngeom or jnp.shape(rgba)[1] not in (3, 4):
        raise ValueError(f"rgba must have shape [{ngeom}, 3 or 4], got {jnp.shape(rgba)}")
    cam2world = cam2world_from_mujoco(d.cam_xpos[camera.cam_ids], d.cam_xmat[camera.cam_ids])
    if jitter is not None:
        check_shape("jitter", jitter, (views, 4, 4), batch=False)
        cam2world = cam2world @ jitter
    origin, rotation = cam2world[:, :3, 3], cam2world[:, :3, :3]
    light = -np.asarray(cfg.light_dir, np.float32) / np.linalg.norm(cfg.light_dir)
    backend = resolve_backend(cfg.backend)
    cast = raycast.CASTERS[backend]

    def tile(x):  # one tile of one view -> distance, geom id, brightness [P]
        view, directions, bounds = x  # camera-frame z = 1 rays: distance along them is z-depth
        pnt, rot = origin[view], rotation[view]
        dist, geom, n = cast(camera, m, d, pnt, rot, directions, bounds)  # camera-frame normal
        # Lambert in the camera frame, with the normal turned to face the camera.
        lit = light @ rot
        cos = lit[0] * n[0] + lit[1] * n[1] + lit[2] * n[2]
        cos = cos * -jnp.sign(n[0] * directions[0] + n[1] * directions[1] + n[2])
        cos = cos / jnp.maximum(jnp.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]), raycast.TINY)
        return dist, geom, cfg.ambient + cfg.diffuse * jnp.maximum(cos, 0.0)

    if backend == "flat":  # whole views side by side: one program over every pixel
        rays = camera.directions.reshape(views, -1, 3).transpose(0, 2, 1)
        out = jax.vmap(tile)((np.arange(views), rays, np.zeros((views, 4), np.float32)))
        dist, geom, shade = (x.reshape(views, cfg.height, cfg.width) for x in out)
    else:
        num_tiles, pixels = camera.tile_directions.shape[1], camera.tile_directions.shape[-1]
        xs = (
            np.repeat(np.arange(views), num_tiles),
            camera.tile_directions.reshape(-1, 3, pixels),
            camera.tile_bounds.reshape(-1, 4),
        )
        # Tiles one after another: on CPU a tile's arrays stay in cache and culling skips work.
        dist, geom, shade = (_untile(camera, x) for x in jax.lax.map(tile, xs))
    missed = geom < 0
    geom = jnp.maximum(geom, 0)
    colour = jnp.asarray(rgba)[geom, :3] * shade[..., None]
    colour = jnp.where(missed[..., None], jnp.asarray(cfg.background), colour)
    return {
        "rgb": jnp.round(jnp.clip(colour, 0.0, 1.0) * 255).astype(jnp.uint8),
        "depth": dist.astype(jnp.float32),
        "seg": jnp.where(missed, 0, jnp.asarray(camera.geom_segment)[geom]),
        "K": jnp.asarray(camera.K),
        "cam2world": cam2world.astype(jnp.float32),
    }


def resolve_backend(backend: str) -> str:
    """The caster "auto" stands for on the default JAX backend: "fused" on CPU (culled tiles
    stay in cache), "flat" elsewhere (one fused kernel per view on a GPU or TPU)."""
    if backend != "auto":
        return backend
    return "fused" if jax.default_backend() == "cpu" else "flat"


def _untile(camera: Camera, x: jax.Array) -> jax.Array:
    """[V * T, P] per-tile values -> [V, H, W] images (the padding cropped)."""
    cfg, views = camera.cfg, camera.num_views
    th, tw = (cfg.tile, cfg.tile) if cfg.tile else (cfg.height, cfg.width)
    ny, nx = -(-cfg.height // th), -(-cfg.width // tw)
    x = x.reshape(views, ny, nx, th, tw).transpose(0, 1, 3, 2, 4)
    return x.reshape(views, ny * th, nx * tw)[:, : cfg.height, : cfg.width]


ACCELERATOR_RAYS = 1 << 24  # rays per rendering pass on a GPU or TPU (render_batch's chunk)


def render_batch(
    camera: Camera,
    m: mjx.Model,
    d: mjx.Data,
    rgba: jax.Array | None = None,
    jitter: jax.Array | None = None,
    chunk: int | None = None,
) -> dict[str, jax.Array]:
    """`render` over a batch of worlds: `d` with a leading axis B, `rgba` [ngeom, C] shared or
    [B, ngeom, C], `jitter` [B, V, 4, 4]; every output gains a leading B axis.

    Worlds are rendered `chunk` at a time (`lax.map`). The default on an accelerator is as many
    worlds as hold `ACCELERATOR_RAYS` rays: XLA keeps several per-ray intermediates of the
    unrolled caster alive, and 4096 worlds of two 128x128 views at once asked an H100 for 60 GiB.
    On CPU the default is 1 world at a time: a batch's working set falls out of cache, and under
    vmap the culling of geoms per tile cannot skip work (it becomes a select), so one world at a
    time is several times faster per world.
    """
    if chunk is None:
        rays = camera.num_views * camera.cfg.height * camera.cfg.width
        chunk = 1 if jax.default_backend() == "cpu" else max(1, ACCELERATOR_RAYS // rays)
    rgba = camera.geom_rgba if rgba is None else rgba
    shared = jnp.ndim(rgba) == 2
    fn = lambda args: render(camera, m, args[0], rgba if shared else args[1], args[2])  # noqa: E731
    xs = (d, None if shared else rgba, jitter)
    if chunk == 1:  # not batch_size=1: that vmaps chunks of 1, turning culling's cond to select
        return jax.lax.map(fn, xs)
    batch = jax.tree.leaves(d)[0].shape[0]
    return jax.lax.map(fn, xs, batch_size=min(chunk or batch, batch))
