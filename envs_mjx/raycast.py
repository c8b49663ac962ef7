"""The camera's ray casters: `mujoco.mjx.ray`'s intersection tests over many pixels at once.

Each caster takes one tile of one view: origin `pnt: [3]`, camera rotation `rot: [3, 3]`
(camera to world), the camera-frame pixel rays `dirs: [3, P]` (component-major, so that the
fused caster reads contiguous rows) with z = 1, and the tile's edges `bounds: [4]`. It returns
the distance along the rays (= z-depth; inf on a miss), the geom id (-1 on a miss) and an
unnormalised camera-frame surface normal as 3 [P] arrays (x, y, z). `envs_mjx.camera` documents
when to use which.

The primitive casters never form the world-frame rays: each geom's rays are its rotation
`rot_g^T rot` applied to the camera-frame rays, which with z = 1 takes 6 multiply-adds per geom
and pixel instead of 9, and the normal goes back to the camera frame through the same matrix.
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


def _cast_mjx(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, dirs, bounds):
    """`mjx.ray` per pixel, normals afterwards from the hit point in the hit geom's frame."""
    del bounds  # mjx.ray tests every visible geom against every ray
    # Hidden geoms go to a group the casts exclude, so mjx.ray drops them at trace time.
    m = m.replace(geom_group=np.where(camera.visible, _SHOWN, _HIDDEN).astype(np.int32))
    if m.mat_rgba.shape[0] == 0:  # mjx.ray indexes mat_rgba even when no geom has a material
        m = m.replace(mat_rgba=jnp.ones((1, 4), m.geom_rgba.dtype))
    vec = (rot @ dirs).T  # world-frame rays [P, 3]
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
    normal = jnp.einsum("nij,nj->ni", xmat, local) @ rot  # world, then camera frame
    # mjx.ray does not say which triangle it hit: a mesh is shaded as if it faced the camera.
    normal = jnp.where(kind == int(_G.mjGEOM_MESH), -dirs.T, normal)
    return dist, geom, [normal[:, 0], normal[:, 1], normal[:, 2]]


def _roots(a, b, c):
    """Both roots x0 <= x1 of a x^2 + 2 b x + c = 0 (a > 0) and whether they are real, as
    mjx.ray solves it; one division (a reciprocal) for the two."""
    det = b * b - a * c
    root = jnp.sqrt(jnp.maximum(det, 0.0))
    inv = 1.0 / a
    return (-b - root) * inv, (-b + root) * inv, det >= mujoco.mjMINVAL


def _smallest(x0, x1, ok):
    """The smallest of two real roots that is >= 0 (inf if none)."""
    return jnp.where(ok & (x0 >= 0), x0, jnp.where(ok & (x1 >= 0), x1, jnp.inf))


def _quadratic(a, b, c):
    """Smallest root x >= 0 of a x^2 + 2 b x + c = 0 (inf if none), as mjx.ray solves it."""
    return _smallest(*_roots(a, b, c))


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _entries(a: jax.Array) -> list:
    """The entries of rotations `a: [..., 3, 3]` as a 3 x 3 nested list of [...] arrays."""
    return [[a[..., i, j] for j in range(3)] for i in range(3)]


def _to_frame(a: list, x: list) -> list:
    """Components of a^T x for rotations `a` (nested entries, `_entries`) and a vector `x` (3
    arrays): x, given in the frame `a` maps to, back in the frame it maps from. Broadcasts."""
    return [a[0][i] * x[0] + a[1][i] * x[1] + a[2][i] * x[2] for i in range(3)]


def _rays_in(a: list, dirs) -> list:
    """Components of a d for the camera-frame rays d = (dirs[0], dirs[1], 1): the rays in the
    frame the rotations `a` (nested entries) map the camera frame to. Broadcasts."""
    return [a[i][0] * dirs[0] + a[i][1] * dirs[1] + a[i][2] for i in range(3)]


def _box_slabs(size, p, v):
    """Per axis, the distances at which rays enter and leave a box's pair of faces on that axis,
    then the last entry and the first exit."""
    inv = [1.0 / jnp.where(jnp.abs(x) < TINY, TINY, x) for x in v]
    lo = [(-size[i] - p[i]) * inv[i] for i in range(3)]
    hi = [(size[i] - p[i]) * inv[i] for i in range(3)]
    t_in = [jnp.minimum(a, b) for a, b in zip(lo, hi, strict=True)]
    t_out = [jnp.maximum(a, b) for a, b in zip(lo, hi, strict=True)]
    near = jnp.maximum(jnp.maximum(t_in[0], t_in[1]), t_in[2])
    far = jnp.minimum(jnp.minimum(t_out[0], t_out[1]), t_out[2])
    return t_in, t_out, near, far


def _first_max(x: list) -> list:
    """Which of 3 arrays is the largest (the first of equals), as 3 boolean arrays."""
    first = (x[0] >= x[1]) & (x[0] >= x[2])
    second = ~first & (x[1] >= x[2])
    return [first, second, ~first & ~second]


def _hit_primitive(kind: int, size, p, v) -> jax.Array:
    """Distance (inf on a miss) along rays to primitives of one type, each in its own frame.

    `size`, the ray origins `p` and directions `v` are 3 arrays each (x, y, z components) that
    broadcast together: scalars of one geom against [N] pixels, or [G, 1] columns of G geoms
    against [G, N] directions. Same surfaces as mjx.ray's tests (a plane only from its front,
    within its size when that is > 0)."""
    vv, vp = _dot(v, v), _dot(v, p)
    if kind == _G.mjGEOM_PLANE:
        t = -p[2] / jnp.minimum(v[2], -TINY)
        ok = (v[2] <= -mujoco.mjMINVAL) & (t >= 0)
        for i in range(2):
            ok &= (size[i] <= 0) | (jnp.abs(p[i] + t * v[i]) <= size[i])
        return jnp.where(ok, t, jnp.inf)
    if kind == _G.mjGEOM_SPHERE:
        return _quadratic(vv, vp, _dot(p, p) - size[0] ** 2)
    if kind == _G.mjGEOM_ELLIPSOID:
        s = [1.0 / x**2 for x in size]
        sv, sp = ([si * x for si, x in zip(s, y, strict=True)] for y in (v, p))
        return _quadratic(_dot(sv, v), _dot(sv, p), _dot(sp, p) - 1.0)
    if kind == _G.mjGEOM_CAPSULE:
        radius, half = size[0], size[1]
        a = jnp.maximum(v[0] * v[0] + v[1] * v[1], TINY)
        radial = p[0] ** 2 + p[1] ** 2 - radius**2
        x0, x1, ok = _roots(a, v[0] * p[0] + v[1] * p[1], radial)
        t = _smallest(x0, x1, ok)
        t = jnp.where(jnp.abs(p[2] + t * v[2]) <= half, t, jnp.inf)
        # Only one cap sphere can be met first: the one beyond the end where the ray enters the
        # infinite cylinder (x0), or leaves it (x1) from inside the capsule. Between that point
        # and the cap the ray is inside the cylinder but outside the capsule, so its z stays
        # beyond that end. mjx.ray tests both caps; this gives the same nearest hit.
        top, bottom = (p[2] - half) ** 2, (p[2] + half) ** 2  # squared axial offsets of the ends
        inside = (radial <= 0) & (
            (jnp.abs(p[2]) <= half) | (radial + jnp.minimum(top, bottom) <= 0)
        )
        up = p[2] + jnp.where(inside, x1, x0) * v[2] >= 0
        side = jnp.where(up, 1.0, -1.0)
        # Either root on the cap's own half: from inside the capsule the exit is the far root.
        c0, c1, ok = _roots(vv, vp - side * half * v[2], radial + jnp.where(up, top, bottom))
        for x in (c0, c1):
            t = jnp.where(ok & (x >= 0) & (side * (p[2] + x * v[2]) >= half) & (x < t), x, t)
        return t
    if kind == _G.mjGEOM_BOX:
        _, _, near, far = _box_slabs(size, p, v)
        t = jnp.where(near >= 0, near, far)  # from inside a box, its far face
        return jnp.where((near <= far) & (far >= 0), t, jnp.inf)
    raise ValueError(f"no fused ray test for geom type {kind}")


def _primitive_normal(kind: int, size, p, v, t) -> list:
    """Local (geom-frame, unnormalised) normal where rays (as in `_hit_primitive`) meet the
    surface at distance `t`: 3 arrays, broadcast."""
    q = [p[i] + t * v[i] for i in range(3)]  # the local hit point
    if kind == _G.mjGEOM_PLANE:
        return [0.0, 0.0, 1.0]
    if kind == _G.mjGEOM_SPHERE:
        return q
    if kind == _G.mjGEOM_ELLIPSOID:
        return [qi * (1.0 / si**2) for qi, si in zip(q, size, strict=True)]
    if kind == _G.mjGEOM_CAPSULE:
        return [q[0], q[1], q[2] - jnp.clip(q[2], -size[1], size[1])]
    if kind == _G.mjGEOM_BOX:
        # The face hit is the slab entered last (or, from inside, left first); render turns
        # normals towards the camera, so the sign does not matter here. Found by comparing the
        # slabs with each other, not for equality with `near`: after XLA's rewrites that
        # equality failed for whole faces in the flat caster (under jit of vmap, on CPU).
        t_in, t_out, near, _ = _box_slabs(size, p, v)
        last_in, first_out = _first_max(t_in), _first_max([-t for t in t_out])
        return [jnp.where(near >= 0, a, b) * 1.0 for a, b in zip(last_in, first_out, strict=True)]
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


def _geom_frames(rot_g: jax.Array, pos_g: jax.Array, pnt: jax.Array, rot: jax.Array):
    """For geoms of rotations `rot_g: [..., 3, 3]` at `pos_g: [..., 3]`: the rotation from the
    camera frame to each geom's frame [..., 3, 3] and the camera origin in each geom's frame
    [..., 3]."""
    rot_t = jnp.swapaxes(rot_g, -1, -2)
    return rot_t @ rot, jnp.einsum("...ij,...j->...i", rot_t, pnt - pos_g)


def _hit(kind: int, pnt, rot, dirs, carry, x):
    """Carry (distance, geom id, camera-frame normal) after testing the rays against one geom
    `x`."""
    (dist, geom, normal), (g, rot_g, pos_g, size_g) = carry, x[:4]
    frame, p = _geom_frames(rot_g, pos_g, pnt, rot)
    a = _entries(frame)
    v = _rays_in(a, dirs)
    if kind == _G.mjGEOM_MESH:
        t, local = _hit_mesh(x[4], p, v)
    else:
        p, size_g = [p[0], p[1], p[2]], [size_g[0], size_g[1], size_g[2]]
        t = _hit_primitive(kind, size_g, p, v)
        local = _primitive_normal(kind, size_g, p, v, t)
    take = t < dist
    normal = [jnp.where(take, w, n) for w, n in zip(_to_frame(a, local), normal, strict=True)]
    return jnp.where(take, t, dist), jnp.where(take, g, geom), normal


def _empty(dirs: jax.Array):
    shape = dirs.shape[1:]
    zero = jnp.zeros(shape, dirs.dtype)
    return jnp.full(shape, jnp.inf, dirs.dtype), jnp.full(shape, -1, jnp.int32), [zero] * 3


def _cast_fused(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, dirs, bounds):
    """The same tests as mjx.ray, one geom per step of a scan over the visible geoms of each
    type, each step over the whole tile in [P] arrays that XLA fuses into a few vectorised loops.
    A geom whose bounding sphere misses the tile's frustum is skipped (`lax.cond`), so a pixel
    pays for the geoms near it, not for the scene; under vmap the skip becomes a select."""
    carry = _empty(dirs)
    for kind, tri, xs in _geom_groups(camera, m, d):
        keep = _in_tile((xs[2] - pnt) @ rot, _bound(kind, xs[3], tri), bounds)

        def step(carry, x, kind=kind):
            hit = lambda c: _hit(kind, pnt, rot, dirs, c, x)  # noqa: E731
            return jax.lax.cond(x[-1], hit, lambda c: c, carry), None

        carry, _ = jax.lax.scan(step, carry, xs + (keep,))
    return carry


def _nearest(a, b):
    """The nearer of two (distance, geom id) hits; at equal distance the lower id."""
    take = (b[0] < a[0]) | ((b[0] == a[0]) & (b[1] < a[1]))
    return jnp.where(take, b[0], a[0]), jnp.where(take, b[1], a[1])


def _cast_flat(camera: "Camera", m: mjx.Model, d: mjx.Data, pnt, rot, dirs, bounds):
    """The fused caster's tests of every pixel against every visible geom, nothing culled, in
    shapes that XLA fuses on a GPU. Per geom type, the rays against all its geoms are one
    elementwise [G, P] program that a single variadic `lax.reduce` over the geoms (the leading
    axis: on a GPU one pixel per lane, looping over the geoms) turns into the nearest hit per
    pixel, so the [G, P] values need never be stored. With the geoms on the minor axis instead
    (rows of 5-20 geoms per pixel) one H100 rendered 76k frames/s, against 151k this way. The
    normal is then worked out for each pixel's nearest geom only, from its type's test redone
    on that geom at the hit distance, with the per-geom values gathered component by component.
    Meshes are tested geom by geom as in `_cast_fused`.

    Ties go to the geom earlier in `_geom_groups` order (by type, then id), as in `_cast_fused`:
    the types are combined in that order taking strictly nearer hits, and meshes come last."""
    del bounds
    dist, geom, _ = _empty(dirs)
    frames, origins = _geom_frames(d.geom_xmat, d.geom_xpos, pnt, rot)  # every geom's
    kinds, meshes = [], []
    for kind, _, xs in _geom_groups(camera, m, d):
        if kind == _G.mjGEOM_MESH:
            meshes.append(xs)
            continue
        kinds.append(kind)
        ids, size_g = xs[0], jnp.asarray(xs[3])
        p = origins[ids]
        v = _rays_in(_entries(frames[ids][:, None]), dirs)  # 3 x [G, P]
        t = _hit_primitive(
            kind, [size_g[:, i, None] for i in range(3)], [p[:, i, None] for i in range(3)], v
        )
        t = jnp.broadcast_to(t, v[0].shape)
        init = (jnp.array(jnp.inf, t.dtype), jnp.array(np.iinfo(np.int32).max, jnp.int32))
        near = jax.lax.reduce((t, jnp.broadcast_to(ids[:, None], t.shape)), init, _nearest, (0,))
        take = near[0] < dist  # only strictly nearer: ties stay with the earlier type
        dist, geom = jnp.where(take, near[0], dist), jnp.where(take, near[1], geom)
    # The per-geom values every pixel needs for its normal, one row each, gathered by hit geom.
    table = jnp.concatenate([frames.reshape(-1, 9), origins, m.geom_size], axis=1).T  # [15, G]
    g = jnp.maximum(geom, 0)
    rows = [row[g] for row in table]  # 15 x [P]: one gather per value, which XLA fuses
    frame_p = [[rows[3 * i + j] for j in range(3)] for i in range(3)]
    p, size_p = [rows[9 + i] for i in range(3)], [rows[12 + i] for i in range(3)]
    v = _rays_in(frame_p, dirs)
    hit_kind = jnp.where(geom < 0, -1, jnp.asarray(camera.geom_type)[g])
    local = [jnp.zeros_like(dist)] * 3
    for kind in kinds:
        n = _primitive_normal(kind, size_p, p, v, dist)
        local = [jnp.where(hit_kind == kind, a, b) for a, b in zip(n, local, strict=True)]
    carry = dist, geom, _to_frame(frame_p, local)
    for xs in meshes:
        for i in range(len(xs[0])):
            carry = _hit(_G.mjGEOM_MESH, pnt, rot, dirs, carry, tuple(x[i] for x in xs))
    return carry


CASTERS = {"fused": _cast_fused, "flat": _cast_flat, "mjx": _cast_mjx}
