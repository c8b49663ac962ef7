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
* "flat": the same tests with the loop over geoms unrolled and nothing culled, whole views at
  once: on a GPU XLA fuses them into one kernel per view that keeps the nearest hit in registers,
  where the scan reads and writes the running result once per geom.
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
_SHOWN, _HIDDEN = 0, mujoco.mjNGROUP - 1  # geom groups the camera's ray casts use internally
BACKENDS = ("auto", "fused", "flat", "mjx")
_RAY_GEOMGROUP = tuple(int(g == _SHOWN) for g in range(mujoco.mjNGROUP))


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
    # image tiles (a scan over geoms); "flat": the same tests unrolled over every geom, whole
    # views at once (one kernel on a GPU); "mjx": mjx.ray per pixel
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


# ------------------------------------------------------------------------------------ casting
# Both casters take one tile of one view: origin `pnt: [3]`, camera rotation `rot: [3, 3]`, world
# rays `vec: [3, P]` (component-major, so that the fused caster reads contiguous rows) with
# camera-frame z = 1, and the tile's edges `bounds: [4]`. They return the distance along `vec`
# (= z-depth; inf on a miss), the geom id (-1 on a miss) and an unnormalised world-frame surface
# normal [3, P].

_TINY = 1e-12  # stands in for a zero ray component or quadratic coefficient


def _cast_mjx(camera: Camera, m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
    """`mjx.ray` per pixel, normals afterwards from the hit point in the hit geom's frame."""
    del rot, bounds  # mjx.ray tests every visible geom against every ray
    # Hidden geoms go to a group the casts exclude, so mjx.ray drops them at trace time.
    m = m.replace(geom_group=np.where(camera.visible, _SHOWN, _HIDDEN).astype(np.int32))
    if m.mat_rgba.shape[0] == 0:  # mjx.ray indexes mat_rgba even when no geom has a material
        m = m.replace(mat_rgba=jnp.ones((1, 4), m.geom_rgba.dtype))
    vec = vec.T
    dist, geom = jax.vmap(lambda v: mjx.ray(m, d, pnt, v, _RAY_GEOMGROUP))(vec)
    dist = jnp.where(geom < 0, jnp.inf, dist)
    g = jnp.maximum(geom, 0)
    xmat, size = d.geom_xmat[g], m.geom_size[g]  # [N, 3, 3], [N, 3]
    p = jnp.einsum("nji,nj->ni", xmat, pnt + dist[:, None] * vec - d.geom_xpos[g])
    kind = jnp.asarray(camera.geom_type)[g][:, None]
    on_axis = jnp.zeros_like(p).at[:, 2].set(jnp.clip(p[:, 2], -size[:, 1], size[:, 1]))
    box_axis = jnp.argmax(jnp.abs(p) / jnp.maximum(size, _TINY), -1)
    local = jnp.select(
        [
            kind == int(t)
            for t in (_G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_BOX)
        ],
        [p, p - on_axis, p / jnp.maximum(size, _TINY) ** 2, jax.nn.one_hot(box_axis, 3) * p],
        default=jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), p.shape),  # planes
    )
    normal = jnp.einsum("nij,nj->ni", xmat, local)
    # mjx.ray does not say which triangle it hit: a mesh is shaded as if it faced the camera.
    return dist, geom, jnp.where(kind == int(_G.mjGEOM_MESH), -vec, normal).T


def _quadratic(a, b, c):
    """Smallest root x >= 0 of a x^2 + 2 b x + c = 0 (inf if none), as mjx.ray solves it."""
    det = b * b - a * c
    root = jnp.sqrt(jnp.maximum(det, 0.0))
    x0, x1 = (-b - root) / a, (-b + root) / a
    ok = det >= mujoco.mjMINVAL
    return jnp.where(ok & (x0 >= 0), x0, jnp.where(ok & (x1 >= 0), x1, jnp.inf))


def _hit_primitive(kind: int, size: jax.Array, p: jax.Array, v: list[jax.Array]):
    """Ray against one primitive in its own frame: origin `p: [3]`, directions v = 3 x [N].

    Returns (distance [N], local normal: 3 arrays broadcastable to [N]). Same surfaces as
    mjx.ray's tests (a plane only from its front, within its size when that is > 0)."""
    vv = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    vp = v[0] * p[0] + v[1] * p[1] + v[2] * p[2]
    at = lambda t: [p[i] + t * v[i] for i in range(3)]  # noqa: E731 - local hit point
    if kind == _G.mjGEOM_PLANE:
        t = -p[2] / jnp.minimum(v[2], -_TINY)
        q = at(t)
        ok = (v[2] <= -mujoco.mjMINVAL) & (t >= 0)
        ok &= ((size[0] <= 0) | (jnp.abs(q[0]) <= size[0])) & (
            (size[1] <= 0) | (jnp.abs(q[1]) <= size[1])
        )
        return jnp.where(ok, t, jnp.inf), [0.0, 0.0, 1.0]
    if kind == _G.mjGEOM_SPHERE:
        t = _quadratic(vv, vp, p @ p - size[0] ** 2)
        return t, at(t)
    if kind == _G.mjGEOM_ELLIPSOID:
        s = 1.0 / size**2
        a = s[0] * v[0] * v[0] + s[1] * v[1] * v[1] + s[2] * v[2] * v[2]
        b = s[0] * v[0] * p[0] + s[1] * v[1] * p[1] + s[2] * v[2] * p[2]
        t = _quadratic(a, b, (s * p) @ p - 1.0)
        return t, [q * si for q, si in zip(at(t), s, strict=True)]
    if kind == _G.mjGEOM_CAPSULE:
        radius, half = size[0], size[1]
        a = jnp.maximum(v[0] * v[0] + v[1] * v[1], _TINY)
        t = _quadratic(a, v[0] * p[0] + v[1] * p[1], p[0] ** 2 + p[1] ** 2 - radius**2)
        t = jnp.where(jnp.abs(p[2] + t * v[2]) <= half, t, jnp.inf)
        for side in (1.0, -1.0):  # the cap spheres, each only beyond its end of the axis
            c = p - jnp.array([0.0, 0.0, side * half])
            t_cap = _quadratic(vv, vp - side * half * v[2], c @ c - radius**2)
            t = jnp.where((side * (p[2] + t_cap * v[2]) >= half) & (t_cap < t), t_cap, t)
        q = at(t)
        return t, [q[0], q[1], q[2] - jnp.clip(q[2], -half, half)]
    if kind == _G.mjGEOM_BOX:
        inv = [1.0 / jnp.where(jnp.abs(x) < _TINY, _TINY, x) for x in v]
        lo = [(-size[i] - p[i]) * inv[i] for i in range(3)]
        hi = [(size[i] - p[i]) * inv[i] for i in range(3)]
        t_in = [jnp.minimum(a, b) for a, b in zip(lo, hi, strict=True)]
        t_out = [jnp.maximum(a, b) for a, b in zip(lo, hi, strict=True)]
        near = jnp.maximum(jnp.maximum(t_in[0], t_in[1]), t_in[2])
        far = jnp.minimum(jnp.minimum(t_out[0], t_out[1]), t_out[2])
        t = jnp.where(near >= 0, near, far)  # from inside a box, its far face
        t = jnp.where((near <= far) & (far >= 0), t, jnp.inf)
        # The face hit is the slab entered last (or, from inside, left first); render turns
        # normals towards the camera, so the sign does not matter here.
        face = [jnp.where(near >= 0, t_in[i] == near, t_out[i] == far) for i in range(3)]
        return t, [jnp.where(face[i], 1.0, 0.0) for i in range(3)]
    raise ValueError(f"no fused ray test for geom type {kind}")


def _hit_mesh(tri: jax.Array, p: jax.Array, v: list[jax.Array]):
    """Ray against triangles `tri: [T, 3, 3]` (geom frame), two-sided like mjx.ray's meshes:
    Moeller-Trumbore over a [N, T] grid; the normal is the hit face's."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]  # [T, 3]
    s = p - tri[:, 0]  # [T, 3], the same for every pixel of the view
    qv = jnp.cross(s, e1)
    v = [x[:, None] for x in v]  # [N, 1] against triangles [T]
    pv = [
        v[1] * e2[:, 2] - v[2] * e2[:, 1],
        v[2] * e2[:, 0] - v[0] * e2[:, 2],
        v[0] * e2[:, 1] - v[1] * e2[:, 0],
    ]
    det = sum(pv[i] * e1[:, i] for i in range(3))
    inv = 1.0 / jnp.where(jnp.abs(det) < _TINY, _TINY, det)
    u = sum(pv[i] * s[:, i] for i in range(3)) * inv
    w = sum(v[i] * qv[:, i] for i in range(3)) * inv
    t = jnp.sum(e2 * qv, axis=-1) * inv
    ok = (jnp.abs(det) >= _TINY) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0)
    t = jnp.where(ok, t, jnp.inf)
    face = jnp.argmin(t, axis=-1)
    normal = jnp.cross(e1, e2)[face]  # [N, 3]
    return jnp.min(t, axis=-1), [normal[:, 0], normal[:, 1], normal[:, 2]]


def _bound(kind: int, size: jax.Array, tri: jax.Array | None) -> jax.Array:
    """Radius [k] of a sphere about each geom's centre that holds the geom (inf for planes)."""
    if kind == _G.mjGEOM_SPHERE:
        return size[:, 0]
    if kind == _G.mjGEOM_CAPSULE:
        return size[:, 0] + size[:, 1]
    if kind == _G.mjGEOM_ELLIPSOID:
        return jnp.max(size, axis=-1)
    if kind == _G.mjGEOM_BOX:
        return jnp.linalg.norm(size, axis=-1)
    if kind == _G.mjGEOM_MESH:
        return jnp.max(jnp.linalg.norm(tri, axis=-1), axis=(1, 2))
    return jnp.full(size.shape[:1], jnp.inf)


def _in_tile(centre: jax.Array, radius: jax.Array, bounds: jax.Array) -> jax.Array:
    """Whether spheres (camera-frame `centre: [k, 3]`, `radius: [k]`) may meet the tile's view
    frustum: False only for a sphere wholly outside one of its five bounding planes."""
    x0, x1, y0, y1 = bounds
    cx, cy, cz = centre[:, 0], centre[:, 1], centre[:, 2]
    reach = -radius * (1 + 1e-5) - 1e-6
    inside = cz >= reach
    for dist, edge in (
        (cx - x0 * cz, x0),
        (x1 * cz - cx, x1),
        (cy - y0 * cz, y0),
        (y1 * cz - cy, y1),
    ):
        inside &= dist / jnp.sqrt(1 + edge * edge) >= reach
    return inside


def _geom_groups(camera: Camera, m: mjx.Model, d: mjx.Data):
    """The visible geoms by type: (kind, ids, per-geom arrays (id, xmat, xpos, size[, tri]))."""
    visible = np.flatnonzero(camera.visible)
    for kind in map(int, np.unique(camera.geom_type[visible])):
        ids = visible[camera.geom_type[visible] == kind]
        tri = None
        if kind == _G.mjGEOM_MESH:  # pad with degenerate triangles, which no ray hits
            tri = np.zeros((len(ids), max(len(camera.triangles[g]) for g in ids), 3, 3), np.float32)
            for i, g in enumerate(ids):
                tri[i, : len(camera.triangles[g])] = camera.triangles[g]
        xs = (ids.astype(np.int32), d.geom_xmat[ids], d.geom_xpos[ids], m.geom_size[ids])
        yield kind, tri, xs + (() if tri is None else (tri,))


def _hit(kind: int, pnt, vec_c, carry, x):
    """Carry (distance, geom id, world normal) after testing the rays against one geom `x`."""
    (dist, geom, normal), (g, rot_g, pos_g, size_g) = carry, x[:4]
    p = rot_g.T @ (pnt - pos_g)  # the ray origin in the geom frame
    v = [sum(rot_g[j, i] * vec_c[j] for j in range(3)) for i in range(3)]
    if kind == _G.mjGEOM_MESH:
        t, local = _hit_mesh(x[4], p, v)
    else:
        t, local = _hit_primitive(kind, size_g, p, v)
    take = t < dist
    world = [sum(rot_g[i, j] * local[j] for j in range(3)) for i in range(3)]
    normal = [jnp.where(take, w, n) for w, n in zip(world, normal, strict=True)]
    return jnp.where(take, t, dist), jnp.where(take, g, geom), normal


def _empty(vec: jax.Array):
    shape = vec.shape[1:]
    zero = jnp.zeros(shape, vec.dtype)
    return jnp.full(shape, jnp.inf, vec.dtype), jnp.full(shape, -1, jnp.int32), [zero] * 3


def _cast_fused(camera: Camera, m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
    """The same tests as mjx.ray, one geom per step of a scan over the visible geoms of each
    type, each step over the whole tile in [P] arrays that XLA fuses into a few vectorised loops.
    A geom whose bounding sphere misses the tile's frustum is skipped (`lax.cond`), so a pixel
    pays for the geoms near it, not for the scene; under vmap the skip becomes a select."""
    vec_c = [vec[0], vec[1], vec[2]]
    carry = _empty(vec)
    for kind, tri, xs in _geom_groups(camera, m, d):
        keep = _in_tile((xs[2] - pnt) @ rot, _bound(kind, xs[3], tri), bounds)

        def step(carry, x, kind=kind):
            hit = lambda c: _hit(kind, pnt, vec_c, c, x)  # noqa: E731
            return jax.lax.cond(x[-1], hit, lambda c: c, carry), None

        carry, _ = jax.lax.scan(step, carry, xs + (keep,))
    dist, geom, normal = carry
    return dist, geom, jnp.stack(normal)


def _cast_flat(camera: Camera, m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
    """The fused caster's tests with the loop over geoms unrolled and nothing culled: every pixel
    tests every visible geom in one elementwise program, which XLA fuses into one kernel that
    keeps the running nearest hit in registers (on a GPU the scan's per-geom passes over memory
    are what cost, not the arithmetic)."""
    del rot, bounds
    vec_c = [vec[0], vec[1], vec[2]]
    carry = _empty(vec)
    for kind, _, xs in _geom_groups(camera, m, d):
        for i in range(len(xs[0])):
            carry = _hit(kind, pnt, vec_c, carry, tuple(x[i] for x in xs))
    dist, geom, normal = carry
    return dist, geom, jnp.stack(normal)


_CASTERS = {"fused": _cast_fused, "flat": _cast_flat, "mjx": _cast_mjx}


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
    cast = _CASTERS[backend]

    def tile(x):  # one tile of one view -> distance, geom id, brightness [P]
        view, directions, bounds = x
        pnt, rot = origin[view], rotation[view]
        vec = rot @ directions  # camera-frame z = 1 rays: distance along them is z-depth
        dist, geom, normal = cast(camera, m, d, pnt, rot, vec, bounds)
        # Lambert, with the normal turned to face the camera.
        cos = light @ normal * -jnp.sign(jnp.sum(normal * vec, axis=0))
        cos = cos / jnp.maximum(jnp.linalg.norm(normal, axis=0), _TINY)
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

    Worlds are rendered `chunk` at a time (`lax.map`), all at once when `chunk` is None on an
    accelerator. On CPU the default is 1 world at a time: a batch's working set falls out of
    cache, and under vmap the culling of geoms per tile cannot skip work (it becomes a select),
    so one world at a time is several times faster per world.
    """
    if chunk is None:
        chunk = 1 if jax.default_backend() == "cpu" else None
    rgba = camera.geom_rgba if rgba is None else rgba
    shared = jnp.ndim(rgba) == 2
    fn = lambda args: render(camera, m, args[0], rgba if shared else args[1], args[2])  # noqa: E731
    xs = (d, None if shared else rgba, jitter)
    if chunk == 1:  # not batch_size=1: that vmaps chunks of 1, turning culling's cond to select
        return jax.lax.map(fn, xs)
    return jax.lax.map(fn, xs, batch_size=chunk or jax.tree.leaves(d)[0].shape[0])
