"""The MJX ray-cast camera against MuJoCo's own OpenGL renderer, and its JAX properties.

MuJoCo's renderer runs in a subprocess with MUJOCO_GL=egl, so the GL backend is chosen before
`import mujoco` whatever this process imported first. Without EGL the comparison fails and says
what is missing; set VLA3D_JAX_SKIP_GL=1 to skip it instead.
"""

import copy
import ctypes.util
import dataclasses
import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import camera as cam
from envs_mjx import raycast
from vla3d_jax import geometry as geo
from vla3d_jax.testing import assert_lowers

# A table on a floor with boxes, spheres, capsules, an ellipsoid and a mesh at various poses; a
# hand (mocap) carrying the wrist camera; a hidden cylinder and an invisible box that the camera
# must not see. offsamples=0: no multisampling, so GL samples pixel centres like the ray caster.
SCENE = """
<mujoco model="camera_test">
  <visual>
    <quality offsamples="0"/>
    <global offwidth="256" offheight="256"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>  <!-- rendering only: no MJX collision pairs to check -->
  </default>
  <asset>
    <material name="wood" rgba="0.55 0.35 0.2 1"/>
    <material name="tile" rgba="0.75 0.75 0.7 1"/>
    <mesh name="octahedron" vertex="0 0 .05  .04 0 0  -.04 0 0  0 .04 0  0 -.04 0  0 0 -.05"/>
  </asset>
  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="tile"/>
    <body name="table" pos="0 0 0.4">
      <geom name="table_top" type="box" size="0.5 0.4 0.02" material="wood"/>
      <geom name="leg_a" type="box" size=".03 .03 .19" pos=".45 .35 -.21" material="wood"/>
      <geom name="leg_b" type="box" size=".03 .03 .19" pos="-.45 -.35 -.21" material="wood"
            rgba="0.3 0.2 0.1 1"/>
      <geom name="hidden_cylinder" type="cylinder" size=".05 .1" pos=".3 0 .12" group="3"/>
      <geom name="ghost_box" type="box" size=".06 .06 .06" pos="-.3 -.25 .1" rgba="1 1 1 0"/>
    </body>
    <body name="red_box" pos=".1 .05 .47" euler="0 0 30">
      <freejoint/><geom type="box" size=".04 .03 .05" rgba=".85 .15 .15 1"/>
    </body>
    <body name="blue_box" pos="-.15 .1 .47" euler="20 10 45">
      <freejoint/><geom type="box" size=".05 .05 .03" rgba=".15 .3 .85 1"/>
    </body>
    <body name="ball" pos="0 -.15 .47">
      <freejoint/><geom type="sphere" size=".05" rgba=".2 .7 .25 1"/>
    </body>
    <body name="pill" pos=".22 -.1 .45" euler="0 90 20">
      <freejoint/><geom type="capsule" size=".025 .06" rgba=".9 .8 .15 1"/>
    </body>
    <body name="pill2" pos="-.25 -.1 .5" euler="30 40 0">
      <freejoint/><geom type="capsule" size=".02 .05" rgba=".55 .25 .7 1"/>
    </body>
    <body name="egg" pos="-.05 .22 .46" euler="0 0 60">
      <freejoint/><geom type="ellipsoid" size=".06 .04 .03" rgba=".95 .5 .1 1"/>
    </body>
    <body name="gem" pos=".3 .2 .48">
      <freejoint/><geom type="mesh" mesh="octahedron" rgba=".15 .75 .8 1"/>
    </body>
    <body name="hand" mocap="true" pos=".05 -.05 .75">
      <geom name="palm" type="box" size=".05 .012 .012" rgba=".7 .7 .7 1"/>
      <geom name="finger_l" type="box" size=".006 .01 .03" pos=".035 0 -.04" rgba=".4 .4 .4 1"/>
      <geom name="finger_r" type="box" size=".006 .01 .03" pos="-.035 0 -.04" rgba=".4 .4 .4 1"/>
      <camera name="wrist" pos="0 -.04 .02" xyaxes="1 0 0 0 .97 .26" fovy="70"/>
    </body>
    <camera name="front" pos="0 -1.2 1.05" xyaxes="1 0 0 0 .6 .8" fovy="45"/>
    <camera name="side" pos=".9 .5 .95" xyaxes="-.5 .87 0 -.5 -.29 .82" fovy="55"/>
  </worldbody>
</mujoco>
"""
VIEWS = ("front", "wrist", "side")
H = W = 128
FREE_BODIES = ("red_box", "blue_box", "ball", "pill", "pill2", "egg", "gem")

# Renders SCENE in MuJoCo's OpenGL renderer for each state of states.npz; writes gl.npz.
_GL_SCRIPT = textwrap.dedent(
    """
    import sys
    import mujoco, numpy as np
    xml, states, out, height, width, *views = sys.argv[1:]
    m = mujoco.MjModel.from_xml_path(xml)
    d = mujoco.MjData(m)
    s = np.load(states)
    r = mujoco.Renderer(m, int(height), int(width))
    result = {"rgb": [], "depth": [], "seg": []}
    for qpos, mocap_pos, mocap_quat in zip(s["qpos"], s["mocap_pos"], s["mocap_quat"]):
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
        mujoco.mj_forward(m, d)
        for key in result:
            r.disable_depth_rendering(); r.disable_segmentation_rendering()
            if key == "depth": r.enable_depth_rendering()
            if key == "seg": r.enable_segmentation_rendering()
            result[key].append([])
            for view in views:
                r.update_scene(d, view)
                result[key][-1].append(r.render().copy())
    r.close()
    np.savez(out, **{k: np.asarray(v) for k, v in result.items()})
    """
)


@pytest.fixture(scope="module")
def scene():
    """(mj_model, mjx_model, camera, geom id of each free body)."""
    m = mujoco.MjModel.from_xml_string(SCENE)
    camera = cam.CameraConfig(cameras=VIEWS, height=H, width=W).create(m)
    geoms = {b: int(m.body_geomadr[m.body(b).id]) for b in FREE_BODIES}
    return m, mjx.put_model(m, impl="jax"), camera, geoms


def make_states(m: mujoco.MjModel, num: int, seed: int = 0) -> dict[str, np.ndarray]:
    """`num` states: state 0 is the model's own; later ones move the free bodies and the hand."""
    rng = np.random.default_rng(seed)
    qpos, mocap_pos, mocap_quat = [], [], []
    for i in range(num):
        q, mp, mq = m.qpos0.copy(), m.body_pos[m.body("hand").id].copy(), np.array([1.0, 0, 0, 0])
        if i:
            for b in FREE_BODIES:
                adr = m.jnt_qposadr[m.body(b).jntadr[0]]
                q[adr : adr + 2] += rng.uniform(-0.05, 0.05, 2)
                quat = rng.normal(size=4)
                q[adr + 3 : adr + 7] = quat / np.linalg.norm(quat)
            mp = mp + rng.uniform(-0.08, 0.08, 3)
            mujoco.mju_euler2Quat(mq, rng.uniform(-0.3, 0.3, 3), "xyz")
        qpos.append(q), mocap_pos.append(mp), mocap_quat.append(mq)
    return {
        k: np.asarray(v)
        for k, v in zip(
            ("qpos", "mocap_pos", "mocap_quat"), (qpos, mocap_pos, mocap_quat), strict=True
        )
    }


def mjx_data(m: mujoco.MjModel, mx: mjx.Model, states: dict[str, np.ndarray]) -> mjx.Data:
    """MJX data of every state (kinematics by mj_forward on the host), stacked on a batch axis."""
    datas = []
    for qpos, mocap_pos, mocap_quat in zip(*states.values(), strict=True):
        d = mujoco.MjData(m)
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
        mujoco.mj_forward(m, d)
        datas.append(mjx.put_data(m, d, impl="jax"))
    return jax.tree.map(lambda *x: jnp.stack(x), *datas)


def world(batch, i):
    return jax.tree.map(lambda x: x[i], batch)


@pytest.fixture(scope="module")
def batch(scene):
    """Four states, their MJX data, and their renders by a jitted vmap of `render`."""
    m, mx, camera, _ = scene
    states = make_states(m, 4)
    data = mjx_data(m, mx, states)
    out = jax.jit(jax.vmap(functools.partial(cam.render, camera, mx)))(data)
    return states, data, jax.tree.map(np.asarray, out)


@pytest.fixture(scope="module")
def render_one(scene):
    """A jitted single-world render(d, rgba [ngeom, 4], jitter [V, 4, 4]) and its trace count."""
    _, mx, camera, _ = scene
    traces = []

    def fn(d, rgba, jitter):
        traces.append(1)
        return cam.render(camera, mx, d, rgba, jitter)

    return jax.jit(fn), traces


def no_jitter():
    return np.broadcast_to(np.eye(4, dtype=np.float32), (len(VIEWS), 4, 4))


def render_gl(tmp_path, states) -> dict[str, np.ndarray]:
    """MuJoCo's OpenGL renders [S, V, ...] of `states`, through EGL in a subprocess."""
    if os.environ.get("VLA3D_JAX_SKIP_GL") == "1":
        pytest.skip("VLA3D_JAX_SKIP_GL=1: comparison with MuJoCo's OpenGL renderer skipped")
    missing = [lib for lib in ("EGL", "OpenGL") if ctypes.util.find_library(lib) is None]
    (tmp_path / "scene.xml").write_text(SCENE)
    np.savez(tmp_path / "states.npz", **states)
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    args = [tmp_path / "scene.xml", tmp_path / "states.npz", tmp_path / "gl.npz", H, W, *VIEWS]
    proc = subprocess.run(
        [sys.executable, "-c", _GL_SCRIPT, *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if proc.returncode != 0:
        pytest.fail(
            "MuJoCo's OpenGL renderer failed with MUJOCO_GL=egl"
            + (f"; libraries not found: {', '.join('lib' + x for x in missing)}" if missing else "")
            + " (install an EGL driver, e.g. Debian's libegl1 + libgl1-mesa-dri, or set "
            f"VLA3D_JAX_SKIP_GL=1 to skip this comparison):\n{proc.stderr[-3000:]}"
        )
    with np.load(tmp_path / "gl.npz") as gl:
        return dict(gl)


def gl_segments(seg_gl: np.ndarray, camera: cam.Camera) -> np.ndarray:
    """MuJoCo's (objid, objtype) [..., 2] -> our segment ids (geoms only; the rest 0)."""
    objid, objtype = seg_gl[..., 0], seg_gl[..., 1]
    is_geom = (objtype == int(mujoco.mjtObj.mjOBJ_GEOM)) & (objid >= 0)
    return np.where(is_geom, camera.geom_segment[np.where(is_geom, objid, 0)], 0)


# ----------------------------------------------------------------------- against MuJoCo's GL


def test_matches_mujoco_renderer(scene, batch, tmp_path):
    m, _, camera, geoms = scene
    states, _, ours = batch
    states = {k: v[:2] for k, v in states.items()}
    gl = render_gl(tmp_path, states)
    far = m.vis.map.zfar * m.stat.extent
    gl_depth = np.where(gl["depth"] >= 0.999 * far, np.inf, gl["depth"])
    depth = ours["depth"][:2]
    both_miss = np.isinf(depth) & np.isinf(gl_depth)
    with np.errstate(invalid="ignore"):  # inf - inf where both miss
        close = both_miss | (np.abs(depth - gl_depth) < 0.01)
    seg_equal = ours["seg"][:2] == gl_segments(gl["seg"], camera)
    for s in range(2):
        for v, view in enumerate(VIEWS):
            assert close[s, v].mean() >= 0.99, (s, view, close[s, v].mean())
            assert seg_equal[s, v].mean() >= 0.98, (s, view, seg_equal[s, v].mean())
    print(f"depth within 1 cm: {close.mean(axis=(2, 3))}, seg equal: {seg_equal.mean(axis=(2, 3))}")
    # Each view sees real content: objects, not only table and floor.
    for v, view in enumerate(VIEWS):
        seen = set(np.unique(ours["seg"][0, v])) & {camera.geom_segment[g] for g in geoms.values()}
        assert len(seen) >= 3, (view, seen)
    # Loose colour check against GL (which adds specular light and a headlight): per segment,
    # the mean colours point the same way in RGB space.
    gl_seg = gl_segments(gl["seg"], camera)
    for g in geoms.values():
        seg_id = camera.geom_segment[g]
        ours_px = ours["rgb"][:2][ours["seg"][:2] == seg_id].astype(float)
        gl_px = gl["rgb"][gl_seg == seg_id].astype(float)
        a, b = ours_px.mean(0), gl_px.mean(0)
        cos = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
        assert cos > 0.98, (g, a, b)


# ------------------------------------------------------------------------ our own properties


def test_hidden_geoms_and_colours(scene, batch):
    m, _, camera, geoms = scene
    _, _, ours = batch
    hidden = [m.geom(n).id for n in ("hidden_cylinder", "ghost_box")]
    assert not camera.visible[hidden].any() and camera.visible.sum() == m.ngeom - 2
    assert not np.isin(ours["seg"], camera.geom_segment[hidden]).any()
    # Colours: MuJoCo's rule, the material's unless the geom sets its own rgba.
    np.testing.assert_allclose(camera.geom_rgba[m.geom("leg_a").id], [0.55, 0.35, 0.2, 1])
    np.testing.assert_allclose(camera.geom_rgba[m.geom("leg_b").id], [0.3, 0.2, 0.1, 1])
    # Each object's mean colour is its geom colour times a brightness between ambient and full.
    cfg = camera.cfg
    for g in geoms.values():
        pixels = ours["rgb"][ours["seg"] == camera.geom_segment[g]] / 255.0
        assert len(pixels) > 50
        want = camera.geom_rgba[g, :3]
        brightness = pixels.mean(0) @ want / (want @ want)
        assert cfg.ambient - 0.01 <= brightness <= cfg.ambient + cfg.diffuse + 0.01
        np.testing.assert_allclose(pixels.mean(0), brightness * want, atol=0.02)
    missed = ours["seg"] == 0
    assert np.isinf(ours["depth"][missed]).all() and (ours["rgb"][missed] == 0).all()


def test_outputs_finite_and_shaped(scene, batch):
    m, _, camera, _ = scene
    _, data, ours = batch
    assert ours["rgb"].shape == (4, 3, H, W, 3) and ours["rgb"].dtype == np.uint8
    assert ours["depth"].shape == ours["seg"].shape == (4, 3, H, W)
    assert ours["depth"].dtype == np.float32 and ours["seg"].dtype == np.int32
    hit = ours["seg"] > 0
    assert np.isfinite(ours["depth"][hit]).all() and (ours["depth"][hit] > 0).all()
    assert hit.mean() > 0.9  # all views look at the table
    np.testing.assert_allclose(
        ours["K"][0], geo.intrinsics_from_fovy(m.cam_fovy[camera.cam_ids], H, W)
    )
    want = geo.cam2world_from_mujoco(
        np.asarray(data.cam_xpos)[:, camera.cam_ids], np.asarray(data.cam_xmat)[:, camera.cam_ids]
    )
    np.testing.assert_allclose(ours["cam2world"], want, atol=1e-6)


def test_depth_lifts_to_surfaces(scene, batch):
    """Lifting our depth with our K and cam2world lands on the surface that seg names."""
    m, _, camera, geoms = scene
    _, data, ours = batch
    points, valid = geo.depth_to_points(ours["depth"][0], ours["K"][0], ours["cam2world"][0])
    points, seg = np.asarray(points)[np.asarray(valid)], ours["seg"][0].reshape(3, -1)[valid]
    top, ball = m.geom("table_top").id, geoms["ball"]
    p = points[seg == camera.geom_segment[top]] - np.asarray(data.geom_xpos[0, top])
    gap = m.geom_size[top] - np.abs(p)  # >= 0 inside the box, 0 on the face a point lies on
    assert len(p) > 1000 and gap.min() > -1e-4 and np.abs(gap.min(-1)).max() < 1e-4
    p = points[seg == camera.geom_segment[ball]] - np.asarray(data.geom_xpos[0, ball])
    assert len(p) > 100
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), m.geom_size[ball, 0], atol=1e-4)


def test_vmap_matches_single_world(scene, batch, render_one):
    m, mx, camera, _ = scene
    _, data, ours = batch
    render, _ = render_one
    rgba = np.broadcast_to(camera.geom_rgba, (4,) + camera.geom_rgba.shape)  # one per world
    chunked = jax.jit(functools.partial(cam.render_batch, camera, mx, chunk=2))(data, rgba)
    for i in range(4):
        one = render(world(data, i), camera.geom_rgba, no_jitter())
        for out in (one, world(chunked, i)):
            np.testing.assert_array_equal(out["seg"], ours["seg"][i])
            np.testing.assert_allclose(out["depth"], ours["depth"][i], rtol=1e-5, atol=1e-4)
            assert np.abs(np.asarray(out["rgb"], int) - ours["rgb"][i]).max() <= 1
            np.testing.assert_allclose(out["cam2world"], ours["cam2world"][i], atol=1e-6)
    assert not np.array_equal(ours["depth"][0], ours["depth"][1])  # the states differ


def test_traces_once(scene, batch, render_one):
    _, _, camera, _ = scene
    _, data, _ = batch
    render, traces = render_one
    for i in range(3):
        jax.block_until_ready(render(world(data, i), camera.geom_rgba + 0.01 * i, no_jitter()))
    assert len(traces) == 1


def test_colour_override_changes_only_that_geom(scene, batch, render_one):
    _, mx, camera, geoms = scene
    _, data, ours = batch
    render, _ = render_one
    target = geoms["ball"]
    rgba = camera.geom_rgba.copy()
    rgba[target] = [1.0, 1.0, 1.0, 1.0]
    out = render(world(data, 0), rgba, no_jitter())
    mask = ours["seg"][0] == camera.geom_segment[target]
    assert mask.sum() > 50
    changed = np.any(np.asarray(out["rgb"]) != ours["rgb"][0], axis=-1)
    assert changed[mask].mean() > 0.99 and not changed[~mask].any()
    np.testing.assert_array_equal(out["seg"], ours["seg"][0])
    with pytest.raises(ValueError, match="rgba must have shape"):
        cam.render(camera, mx, world(data, 0), rgba[:-1])


def test_jitter(scene, batch, render_one):
    _, _, camera, _ = scene
    _, data, ours = batch
    render, _ = render_one
    keys = jax.random.split(jax.random.key(0), 2)
    jitter = jax.vmap(functools.partial(cam.sample_jitter, camera))(keys)
    np.testing.assert_array_equal(jitter[0], cam.sample_jitter(camera, keys[0]))  # seeded
    assert not np.allclose(jitter[0], jitter[1])
    rotation, offset = np.asarray(jitter[..., :3, :3]), np.asarray(jitter[..., :3, 3])
    np.testing.assert_allclose(
        rotation @ np.swapaxes(rotation, -1, -2),
        np.broadcast_to(np.eye(3), rotation.shape),
        atol=1e-6,
    )
    assert np.abs(offset).max() <= camera.cfg.jitter_pos
    angle = np.degrees(np.arccos(np.clip((np.trace(rotation, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    assert 0 < angle.max() <= camera.cfg.jitter_rot_deg * np.sqrt(3) + 1e-3
    out = render(world(data, 0), camera.geom_rgba, jitter[0])
    np.testing.assert_allclose(out["cam2world"], ours["cam2world"][0] @ jitter[0], atol=1e-6)
    assert (np.asarray(out["seg"]) != ours["seg"][0]).mean() > 0.001  # the views moved


def test_backends_and_tiles_agree(scene, batch):
    """mjx.ray per pixel, our tiled caster with padding (tile 16 does not divide 40) or one
    tile per view, and the unrolled flat caster see the same scene at an odd image size."""
    m, mx, _, _ = scene
    _, data, _ = batch
    outs = []
    for backend, tile in (("mjx", 0), ("fused", 16), ("fused", 0), ("flat", 16)):
        cfg = cam.CameraConfig(cameras=VIEWS, height=24, width=40, backend=backend, tile=tile)
        render = jax.jit(functools.partial(cam.render_batch, cfg.create(m), mx))
        outs.append(jax.tree.map(np.asarray, render(data)))
    for out in outs[1:]:
        np.testing.assert_array_equal(out["seg"], outs[0]["seg"])
        np.testing.assert_allclose(out["depth"], outs[0]["depth"], rtol=1e-3, atol=1e-3)
        mesh = np.isin(out["seg"], [m.body_geomadr[m.body("gem").id] + 1])  # flat in mjx
        assert np.abs(out["rgb"].astype(int) - outs[0]["rgb"])[~mesh].max() <= 2
    assert outs[0]["seg"].shape == (4, 3, 24, 40) and (outs[0]["seg"] > 0).mean() > 0.8


# Coincident twins of two types: a ray meets each pair at exactly the same distance.
TWINS = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size=".3 .3 .01"/>
    <geom name="box_a" type="box" size=".05 .04 .05" pos="-.1 0 .05" euler="0 0 20"/>
    <geom name="box_b" type="box" size=".05 .04 .05" pos="-.1 0 .05" euler="0 0 20"/>
    <geom name="ball_a" type="sphere" size=".05" pos=".1 0 .05"/>
    <geom name="ball_b" type="sphere" size=".05" pos=".1 0 .05"/>
    <camera name="top" pos="0 -.6 .5" xyaxes="1 0 0 0 .64 .77" fovy="60"/>
  </worldbody>
</mujoco>
"""


def cast_views(camera: cam.Camera, mx: mjx.Model, data: mjx.Data, backend: str):
    """A caster's (distance [B, V, P], geom id, normal [B, V, 3, P]) over whole views, through
    jit of vmap over the worlds of `data` as `render_batch` runs it."""

    def one(d):
        c2w = geo.cam2world_from_mujoco(d.cam_xpos[camera.cam_ids], d.cam_xmat[camera.cam_ids])
        outs = []
        for v in range(camera.num_views):
            pnt, rot = c2w[v, :3, 3], c2w[v, :3, :3]
            dirs, bounds = camera.tile_directions[v, 0], camera.tile_bounds[v, 0]
            dist, geom, normal = raycast.CASTERS[backend](camera, mx, d, pnt, rot, dirs, bounds)
            outs.append((dist, geom, jnp.stack(normal)))
        return jax.tree.map(lambda *x: jnp.stack(x), *outs)

    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(data))


def test_flat_caster_matches_fused(scene, batch):
    """The flat caster's distances, geom ids and normals are the fused caster's: on the test
    scene (meshes and misses included), and where coincident twins tie (the lower id wins)."""
    m, mx, _, _ = scene
    _, data, _ = batch
    twins = mujoco.MjModel.from_xml_string(TWINS)
    d = mujoco.MjData(twins)
    mujoco.mj_forward(twins, d)
    twin_data = jax.tree.map(lambda x: x[None], mjx.put_data(twins, d, impl="jax"))
    cases = ((m, mx, data, VIEWS), (twins, mjx.put_model(twins, impl="jax"), twin_data, ("top",)))
    for model, mxm, dat, views in cases:
        camera = cam.CameraConfig(cameras=views, height=48, width=48, tile=0).create(model)
        (dist, geom, normal), want = (cast_views(camera, mxm, dat, b) for b in ("flat", "fused"))
        np.testing.assert_array_equal(geom, want[1])
        hit = geom >= 0
        assert 0.05 < hit.mean() < 0.99  # hits and misses
        assert np.isinf(dist[~hit]).all() and (normal.transpose(0, 1, 3, 2)[~hit] == 0).all()
        np.testing.assert_allclose(dist[hit], want[0][hit], rtol=1e-4, atol=1e-4)
        unit = [x.transpose(0, 1, 3, 2)[hit] for x in (normal, want[2])]
        unit = [x / np.linalg.norm(x, axis=-1, keepdims=True) for x in unit]
        assert np.sum(unit[0] * unit[1], axis=-1).min() > 0.999
    seen = set(np.unique(geom)) - {-1}
    assert seen == {twins.geom(n).id for n in ("floor", "box_a", "ball_a")}, seen


def _first_crossing(p: np.ndarray, v: np.ndarray, radius: float, half: float) -> np.ndarray:
    """Brute force: the first t >= 0 where the ray p + t v crosses a capsule's surface (z axis),
    from a fine march over t in [0, 1] refined by bisection; inf if it never does."""

    def outside(t):  # signed distance to the capsule, > 0 outside
        q = p[:, None] + t[..., None] * v[:, None]
        axis = np.zeros_like(q)
        axis[..., 2] = np.clip(q[..., 2], -half, half)
        return np.linalg.norm(q - axis, axis=-1) - radius

    t = np.broadcast_to(np.linspace(0.0, 1.0, 20001), (len(p), 20001))
    sign = np.sign(outside(t))
    change = sign != sign[:, :1]
    first = np.argmax(change, axis=1)
    lo, hi = t[np.arange(len(p)), first - 1], t[np.arange(len(p)), first]
    start = sign[:, 0]
    for _ in range(40):
        mid = (lo + hi) / 2
        same = np.sign(outside(mid[:, None]))[:, 0] == start
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    return np.where(change.any(axis=1), hi, np.inf)


def test_capsule_hit_matches_brute_force():
    """The capsule test (the side, then only the cap on the entry side) finds the first surface
    crossing: rays from outside, from inside the capsule (its exit), from inside the infinite
    cylinder beyond an end, and parallel to the axis."""
    radius, half = 0.03, 0.06
    rng = np.random.default_rng(0)
    n = 3000
    p = rng.uniform([-0.12, -0.12, -0.2], [0.12, 0.12, 0.2], (n, 3))
    p[:300] *= [0.2, 0.2, 0.9]  # inside the capsule or its cylinder
    p[300:600, :2] *= 0.15  # above or below an end, inside the infinite cylinder
    # Aim most rays at points near the capsule, so that they hit; the rest point anywhere.
    aim = rng.uniform([-radius, -radius, -half - radius], [radius, radius, half + radius], (n, 3))
    v = np.where(rng.uniform(size=(n, 1)) < 0.8, aim - p, rng.normal(size=(n, 3)))
    v[600:700, :2] = 0.0  # parallel to the axis
    v = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True)  # length 0.5: t in [0, 1] spans 0.5 m
    want = _first_crossing(p, v, radius, half)
    got = np.asarray(
        raycast._hit_primitive(
            mujoco.mjtGeom.mjGEOM_CAPSULE,
            [jnp.float32(radius), jnp.float32(half), jnp.float32(0.0)],
            [jnp.asarray(p[:, i], jnp.float32) for i in range(3)],
            [jnp.asarray(v[:, i], jnp.float32) for i in range(3)],
        )
    )
    hit = np.isfinite(want)
    axis = np.zeros_like(p)
    axis[:, 2] = np.clip(p[:, 2], -half, half)
    inside = np.linalg.norm(p - axis, axis=1) < radius
    assert 0.4 < hit.mean() < 0.95 and inside.sum() > 50  # hits, misses and exits
    np.testing.assert_array_equal(np.isfinite(got), hit)
    np.testing.assert_allclose(got[hit], want[hit], atol=2e-5)


def test_lowers_for_tpu(scene, batch):
    _, mx, camera, _ = scene
    _, data, _ = batch
    jitter = np.broadcast_to(no_jitter(), (4, len(VIEWS), 4, 4))
    assert_lowers(
        functools.partial(cam.render_batch, camera, mx), data, camera.geom_rgba[:, :3], jitter
    )
    assert_lowers(jax.vmap(functools.partial(cam.render, camera, mx)), data)
    flat = dataclasses.replace(camera.cfg, backend="flat").create(scene[0])
    assert_lowers(jax.vmap(functools.partial(cam.render, flat, mx)), data)


def test_auto_backend_resolves_by_platform():
    assert cam.resolve_backend("auto") == ("fused" if jax.default_backend() == "cpu" else "flat")
    assert cam.resolve_backend("mjx") == "mjx"
    with pytest.raises(ValueError, match="backend must be one of"):
        cam.CameraConfig(backend="opengl")


def test_model_without_materials():
    """mjx.ray indexes mat_rgba, which is empty in a model with no <material>: both casters must
    still render one."""
    m = mujoco.MjModel.from_xml_string(
        """<mujoco><worldbody><geom type="box" size="1 1 .1" rgba="1 0 0 1"/>
        <camera name="top" pos="0 0 1"/></worldbody></mujoco>"""
    )
    assert m.nmat == 0
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mx, d = mjx.put_model(m, impl="jax"), mjx.put_data(m, d, impl="jax")
    for backend in ("mjx", "fused", "flat"):
        camera = cam.CameraConfig(cameras=("top",), height=8, width=8, backend=backend).create(m)
        out = jax.jit(functools.partial(cam.render, camera, mx))(d)
        assert (np.asarray(out["seg"]) == 1).all()
        np.testing.assert_allclose(out["depth"], 0.9, atol=1e-6)


def test_segments_and_config_errors(scene):
    m, _, _, geoms = scene
    by_body = cam.body_segments(m)
    assert by_body[m.geom("floor").id] == 0 and by_body[geoms["ball"]] == m.body("ball").id
    named = cam.body_segments(m, {"table": 3, "ball": 7})
    assert named[m.geom("leg_a").id] == 3 and named[geoms["ball"]] == 7
    assert named[geoms["red_box"]] == 0 and named[m.geom("floor").id] == 0
    with pytest.raises(ValueError, match="'nope' is not in the model"):
        cam.CameraConfig(cameras=("front", "nope")).create(m)
    with pytest.raises(ValueError, match="geom_segment"):
        cam.CameraConfig(cameras=("front",)).create(m, geom_segment=np.zeros(3, int))
    with pytest.raises(ValueError, match="repeated"):
        cam.CameraConfig(cameras=("front", "front"))
    shown = copy.copy(m)
    shown.geom_group[m.geom("hidden_cylinder").id] = 0
    assert m.geom_group[m.geom("hidden_cylinder").id] == 3
    with pytest.raises(ValueError, match="hidden_cylinder"):
        cam.CameraConfig(cameras=("front",)).create(shown)
    camera = cam.CameraConfig(cameras=("front",), hide_unsupported=True).create(shown)
    assert not camera.visible[m.geom("hidden_cylinder").id]
