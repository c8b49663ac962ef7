"""The camera's ray casters: `mujoco.mjx.ray`'s intersection tests over many pixels at once.

Each caster takes one tile of one view: origin `pnt: [3]`, camera rotation `rot: [3, 3]`, world
rays `vec: [3, P]` (component-major, so that the fused caster reads contiguous rows) with
camera-frame z = 1, and the tile's edges `bounds: [4]`. It returns the distance along `vec`
(= z-depth; inf on a miss), the geom id (-1 on a miss) and an unnormalised world-frame surface
normal [3, P]. `envs_mjx.camera` documents when to use which.
"""

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

if TYPE_CHECKING:
    from envs_mjx.camera import Camera

_G = mujoco.mjtGeom
_SHOWN, _HIDDEN = 0, mujoco.mjNGROUP - 1  # geom groups the casts use internally
_RAY_GEOMGROUP = tuple(int(g == _SHOWN) for g in range(mujoco.mjNGROUP))

TINY = 1e-12  # stands in for a zero ray component or quadratic coefficient


def _cast_mjx(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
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
    box_axis = jnp.argmax(jnp.abs(p) / jnp.maximum(size, TINY), -1)
    local = jnp.select(
        [
            kind == int(t)
            for t in (_G.mjGEOM_SPHERE, _G.mjGEOM_CAPSULE, _G.mjGEOM_ELLIPSOID, _G.mjGEOM_BOX)
        ],
        [p, p - on_axis, p / jnp.maximum(size, TINY) ** 2, jax.nn.one_hot(box_axis, 3) * p],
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
        t = -p[2] / jnp.minimum(v[2], -TINY)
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
        a = jnp.maximum(v[0] * v[0] + v[1] * v[1], TINY)
        t = _quadratic(a, v[0] * p[0] + v[1] * p[1], p[0] ** 2 + p[1] ** 2 - radius**2)
        t = jnp.where(jnp.abs(p[2] + t * v[2]) <= half, t, jnp.inf)
        for side in (1.0, -1.0):  # the cap spheres, each only beyond its end of the axis
            c = p - jnp.array([0.0, 0.0, side * half])
            t_cap = _quadratic(vv, vp - side * half * v[2], c @ c - radius**2)
            t = jnp.where((side * (p[2] + t_cap * v[2]) >= half) & (t_cap < t), t_cap, t)
        q = at(t)
        return t, [q[0], q[1], q[2] - jnp.clip(q[2], -half, half)]
    if kind == _G.mjGEOM_BOX:
        inv = [1.0 / jnp.where(jnp.abs(x) < TINY, TINY, x) for x in v]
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
    inv = 1.0 / jnp.where(jnp.abs(det) < TINY, TINY, det)
    u = sum(pv[i] * s[:, i] for i in range(3)) * inv
    w = sum(v[i] * qv[:, i] for i in range(3)) * inv
    t = jnp.sum(e2 * qv, axis=-1) * inv
    ok = (jnp.abs(det) >= TINY) & (u >= 0) & (w >= 0) & (u + w <= 1) & (t >= 0)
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


def _geom_groups(camera: "Camera", m: mjx.Model, d: mjx.Data):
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


def _cast_fused(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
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


def _cast_flat(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, vec, bounds):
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


CASTERS = {"fused": _cast_fused, "flat": _cast_flat, "mjx": _cast_mjx}
