"""Geometry, point sampling and the analytic scene, against numpy references, closed-form scenes
and MuJoCo's own camera."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vla3d_jax import geometry as geo
from vla3d_jax import point_sampling as ps
from vla3d_jax import synthetic
from vla3d_jax.testing import assert_lowers

H, W = 32, 48
TARGET = np.array([0.0, 0.0, 0.05], np.float32)
# A box of known size, seen from two opposite sides (each view sees three of its faces).
TRUE_BOX = np.array([-0.10, -0.06, 0.0, 0.10, 0.06, 0.15], np.float32)
EYES = np.array([[0.45, -0.35, 0.35], [-0.45, 0.35, 0.35]], np.float32)


@pytest.fixture(scope="module")
def box_views():
    """Box id 7 rendered from both EYES: K, cam2world [2, 4, 4], rgb, depth, seg [2, H, W]."""
    scene = synthetic.make_scene([TRUE_BOX[:3]], [TRUE_BOX[3:]], [[0.9, 0.1, 0.1]], box_ids=[7])
    K = geo.intrinsics_from_fovy(45.0, H, W)
    cam2world = geo.look_at(EYES, TARGET)
    return (K, cam2world, *synthetic.render_boxes(scene, K, cam2world, H, W))


# ---------------------------------------------------------------------- numpy references


def np_depth_to_points(depth, K, cam2world, min_depth, max_depth):
    """depth: [H, W] -> points [H*W, 3] (invalid: 0), valid [H*W], one pixel at a time."""
    points, valid = [], []
    for v in range(depth.shape[0]):
        for u in range(depth.shape[1]):
            z = float(depth[v, u])
            ok = np.isfinite(z) and min_depth < z < max_depth
            x, y = (u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1]
            cam = np.array([x * z, y * z, z])
            points.append(cam2world[:3, :3] @ cam + cam2world[:3, 3] if ok else np.zeros(3))
            valid.append(ok)
    return np.array(points), np.array(valid)


def np_fps(points, valid, num_samples):
    """Textbook farthest-point sampling in float64 from the first valid point."""
    points = points.astype(np.float64)
    picks, nearest = [int(np.argmax(valid))], np.full(len(points), np.inf)
    for _ in range(1, num_samples):
        nearest = np.minimum(nearest, np.sum((points - points[picks[-1]]) ** 2, axis=-1))
        picks.append(int(np.argmax(np.where(valid, nearest, -1.0))))
    return picks


def np_voxel_representatives(points, valid, voxel_size, offset=0.0):
    """Per occupied voxel (lexicographic cell order): the valid point nearest the centroid, and
    that squared distance; plus every point's cell."""
    cells = np.floor((points - np.float32(offset)) / np.float32(voxel_size)).astype(np.int64)
    reps, dist = [], []
    for cell in np.unique(cells[valid], axis=0):
        members = np.flatnonzero(valid & np.all(cells == cell, axis=-1))
        centroid = points[members].astype(np.float64).mean(axis=0)
        d2 = np.sum((points[members] - centroid) ** 2, axis=-1)
        reps.append(members[np.argmin(d2)])
        dist.append(d2.min())
    return np.array(reps), np.array(dist), cells


def random_camera(rng):
    eye = rng.uniform([0.6, -0.6, 0.4], [1.0, 0.6, 0.9]).astype(np.float32)
    return geo.look_at(eye, TARGET)


# --------------------------------------------------------------------------------- cameras


def test_intrinsics_from_fovy_is_vertical_and_centred():
    K = np.asarray(geo.intrinsics_from_fovy(60.0, H, W))
    f = (H / 2) / np.tan(np.deg2rad(30.0))
    np.testing.assert_allclose(K, [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], rtol=1e-6)
    assert geo.intrinsics_from_fovy(jnp.array([45.0, 60.0]), H, W).shape == (2, 3, 3)


def test_look_at_is_a_right_handed_opencv_camera():
    cam2world = np.asarray(geo.look_at(np.array([1.0, -0.5, 0.8]), TARGET))
    rotation = cam2world[:3, :3]
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(rotation), 1.0, atol=1e-6)
    K = geo.intrinsics_from_fovy(50.0, H, W)
    world = np.stack([TARGET, TARGET + [0, 0, 0.1]])
    uv, depth = geo.project_points(world, K, cam2world)
    np.testing.assert_allclose(uv[0], [W / 2, H / 2], atol=1e-4)  # the target is centred
    assert uv[1, 1] < uv[0, 1] and depth[0] > 0  # world up is image up (smaller row)


def test_mujoco_frame_round_trip():
    cam2world = random_camera(np.random.default_rng(0))
    xpos, xmat = geo.mujoco_from_cam2world(cam2world)
    np.testing.assert_allclose(geo.cam2world_from_mujoco(xpos, xmat), cam2world, atol=1e-6)
    np.testing.assert_allclose(
        geo.cam2world_from_mujoco(xpos, xmat.reshape(3, 3)), cam2world, atol=1e-6
    )
    # MuJoCo cameras look along their -z axis, OpenCV ones along +z.
    np.testing.assert_allclose(-np.reshape(xmat, (3, 3))[:, 2], cam2world[:3, 2], atol=1e-6)


_MJCF = """
<mujoco>
  <visual><global ipd="0"/></visual>
  <asset><material name="grey" rgba="0.5 0.5 0.5 1"/></asset>
  <worldbody>
    <geom type="plane" size="0 0 1" material="grey"/>
    <geom type="box" pos="0.15 0.05 0.08" size="0.1 0.07 0.08" material="grey"/>
    <camera mode="fixed" pos="0.7 -0.45 0.5" xyaxes="0.55 0.8 0.25 -0.45 0.3 0.84" fovy="50"/>
  </worldbody>
</mujoco>
"""


def test_camera_convention_matches_mujoco():
    model = mujoco.MjModel.from_xml_string(_MJCF)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    h, w = 12, 18
    K = geo.intrinsics_from_fovy(model.cam_fovy[0], h, w)
    cam2world = geo.cam2world_from_mujoco(data.cam_xpos[0], data.cam_xmat[0])
    scene = synthetic.make_scene([[0.05, -0.02, 0.0]], [[0.25, 0.12, 0.16]], [[1, 0, 0]])
    _, depth, seg = synthetic.render_boxes(scene, K, cam2world, h, w)
    assert 0 < np.sum(seg == 1) < h * w / 2

    # MuJoCo's own mouse-selection ray through a pixel centre (which uses its rendering camera,
    # vertical fovy and aspect ratio) hits a point our projection puts back on that pixel centre.
    scn = mujoco.MjvScene(model, maxgeom=10)
    camera, option = mujoco.MjvCamera(), mujoco.MjvOption()
    camera.type, camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, 0
    mujoco.mjv_updateScene(model, data, option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, scn)
    on_box = tuple(np.argwhere(np.asarray(seg) == 1)[0])
    for v, u in [(0, 0), (h // 2, w // 2), (h - 1, w - 1), (3, w - 4), (h - 2, 2), on_box]:
        point, geom, flex, skin = np.zeros(3), *(np.full(1, -1, np.int32) for _ in range(3))
        relx, rely = (u + 0.5) / w, 1 - (v + 0.5) / h  # MuJoCo's viewport y points up
        mujoco.mjv_select(model, data, option, w / h, relx, rely, scn, point, geom, flex, skin)
        uv, z = geo.project_points(point[None].astype(np.float32), K, cam2world)
        np.testing.assert_allclose(uv[0], [u + 0.5, v + 0.5], atol=1e-3)
        np.testing.assert_allclose(z[0], depth[v, u], rtol=1e-5)
        assert geom[0] == seg[v, u]  # geom 0 is the floor, geom 1 the box

    # mj_ray along our unit pixel rays: its ray distances are our z-depth once converted.
    origin, directions = geo.camera_rays(K, cam2world, h, w)
    np.testing.assert_allclose(origin, data.cam_xpos[0], atol=1e-6)
    distance, geoms = np.zeros((h, w), np.float32), np.zeros((h, w), np.int32)
    for v in range(h):
        for u in range(w):
            geom = np.zeros(1, np.int32)
            ray = np.asarray(directions[v, u], np.float64)
            distance[v, u] = mujoco.mj_ray(model, data, data.cam_xpos[0], ray, None, 1, -1, geom)
            geoms[v, u] = geom[0]
    np.testing.assert_array_equal(geoms, seg)
    np.testing.assert_allclose(geo.z_depth_from_ray_distance(distance, K), depth, rtol=1e-5)


def test_ray_distance_and_z_depth_convert_both_ways():
    K = geo.intrinsics_from_fovy(70.0, H, W)
    cam2world = random_camera(np.random.default_rng(1))
    depth = np.random.default_rng(2).uniform(0.5, 3.0, (H, W)).astype(np.float32)
    distance = geo.ray_distance_from_z_depth(depth, K)
    points, _ = geo.depth_to_points(depth, K, cam2world)
    expected = np.linalg.norm(points - cam2world[:3, 3], axis=-1).reshape(H, W)
    np.testing.assert_allclose(distance, expected, rtol=1e-5)
    np.testing.assert_allclose(geo.z_depth_from_ray_distance(distance, K), depth, rtol=1e-6)
    assert np.all(distance >= depth)


# ------------------------------------------------------------------------ lifting, fusion


def test_plane_at_known_depth():
    empty = synthetic.make_scene(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)))
    K = geo.intrinsics_from_fovy(60.0, H, W)
    # Straight down from 1.3 m: z-depth (not ray distance) is 1.3 at every pixel.
    down = geo.look_at(np.array([0.2, -0.1, 1.3]), np.array([0.2, -0.1, 0.0]), up=(0.0, 1.0, 0.0))
    rgb, depth, seg = synthetic.render_boxes(empty, K, down, H, W)
    np.testing.assert_allclose(depth, 1.3, rtol=1e-6)
    assert np.all(seg == 0)
    # Lambertian grey under a head light: brightest at the centre, never above the plane colour.
    assert np.all(rgb[..., 0] == rgb[..., 2]) and float(rgb.max()) <= 0.5 + 1e-6
    assert float(rgb[H // 2, W // 2, 0]) > float(rgb[0, 0, 0]) > 0.15
    # Tilted, with boxes in view: every lifted ground-plane pixel lies on z = 0.
    tilted = random_camera(np.random.default_rng(3))
    _, depth, seg = synthetic.render_boxes(synthetic.demo_scene(), K, tilted, H, W)
    points, valid = geo.depth_to_points(depth, K, tilted)
    plane = np.asarray(valid) & (np.asarray(seg).reshape(-1) == 0)
    assert plane.sum() > H * W / 4 and len(np.unique(seg)) > 1
    np.testing.assert_allclose(np.asarray(points)[plane, 2], 0.0, atol=1e-5)


def test_depth_to_points_matches_numpy_and_masks_invalid_depth():
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.2, 4.0, (2, H, W)).astype(np.float32)
    depth[0, 0, :4] = [np.nan, np.inf, 0.0, -1.0]
    depth[1, 5, 5], depth[1, 6, 6] = 0.1, 3.9  # below min_depth / above max_depth
    K = np.stack([geo.intrinsics_from_fovy(f, H, W) for f in (45.0, 80.0)])
    cam2world = np.stack([random_camera(rng) for _ in range(2)])
    points, valid = geo.depth_to_points(depth, K, cam2world, 0.15, 3.8)
    assert points.shape == (2, H * W, 3) and valid.shape == (2, H * W)
    for b in range(2):
        ref_points, ref_valid = np_depth_to_points(depth[b], K[b], cam2world[b], 0.15, 3.8)
        np.testing.assert_array_equal(valid[b], ref_valid)
        np.testing.assert_allclose(points[b], ref_points, atol=2e-5)
    assert not valid[0, :4].any() and not valid[1, 5 * W + 5] and not valid[1, 6 * W + 6]
    assert np.all(np.asarray(points)[~np.asarray(valid)] == 0) and np.all(np.isfinite(points))


def test_project_unproject_round_trip():
    rng = np.random.default_rng(5)
    K, cam2world = geo.intrinsics_from_fovy(55.0, H, W), random_camera(rng)
    depth = rng.uniform(0.3, 2.0, (H, W)).astype(np.float32)
    points, _ = geo.depth_to_points(depth, K, cam2world)
    uv, z = geo.project_points(points, K, cam2world)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    np.testing.assert_allclose(uv, np.stack([u, v], -1).reshape(-1, 2), atol=2e-3)
    np.testing.assert_allclose(z, depth.reshape(-1), rtol=1e-5)


def test_fuse_views_keeps_colour_and_ids_per_point(box_views):
    K, cam2world, rgb, depth, seg = box_views
    cloud = geo.fuse_views(depth, K, cam2world, rgb=rgb, seg=seg, max_depth=10.0)
    assert cloud.points.shape == (2 * H * W, 3) and cloud.rgb.shape == (2 * H * W, 3)
    second, _ = geo.depth_to_points(depth[1], K, cam2world[1])
    np.testing.assert_array_equal(cloud.points[H * W :], second)
    np.testing.assert_array_equal(cloud.seg, np.asarray(seg).reshape(-1))
    np.testing.assert_array_equal(cloud.rgb, np.asarray(rgb).reshape(-1, 3))
    # One image stack seen under a batch of 3 rigs: K / cam2world carry the batch axis.
    rigs = np.stack([cam2world] * 3)
    batched = geo.fuse_views(depth, K, rigs, rgb=rgb, seg=seg)
    assert batched.points.shape == (3, 2 * H * W, 3) and batched.seg.shape == (3, 2 * H * W)
    np.testing.assert_array_equal(batched.points[2], cloud.points)
    np.testing.assert_array_equal(batched.rgb[1], cloud.rgb)
    with pytest.raises(ValueError, match=r"seg must have shape \[2, 32, 48\], got \(32, 48\)"):
        geo.fuse_views(depth, K, cam2world, seg=seg[0])


# ----------------------------------------------------------------------------------- boxes


def test_boxes_from_segmentation_recovers_the_visible_box(box_views):
    K, cam2world, _, depth, seg = box_views
    single_iou = []
    for view in range(2):
        points, valid = geo.depth_to_points(depth[view], K, cam2world[view])
        boxes, present = geo.boxes_from_segmentation(points, valid, seg[view].reshape(-1), [7, 3])
        box = np.asarray(boxes[0])
        assert present.tolist() == [True, False]
        np.testing.assert_allclose(box[5], TRUE_BOX[5], atol=1e-5)  # the top face is seen
        assert np.all(box[:3] >= TRUE_BOX[:3] - 1e-5) and np.all(box[3:] <= TRUE_BOX[3:] + 1e-5)
        # An absent object gets the empty box, which overlaps nothing.
        assert np.all(boxes[1, :3] == np.inf) and np.all(boxes[1, 3:] == -np.inf)
        assert float(geo.box_iou(boxes[1], TRUE_BOX)) == 0.0
        single_iou.append(float(geo.box_iou(box, TRUE_BOX)))
    cloud = geo.fuse_views(depth, K, cam2world, seg=seg)
    fused, present = geo.boxes_from_segmentation(cloud.points, cloud.valid, cloud.seg, [7])
    fused_iou = float(geo.box_iou(fused[0], TRUE_BOX))
    assert present[0] and fused_iou > max(single_iou) and fused_iou > 0.97


def test_boxes_from_segmentation_matches_numpy_per_batch():
    rng = np.random.default_rng(6)
    points = rng.normal(size=(3, 200, 3)).astype(np.float32)
    valid, seg = rng.random((3, 200)) < 0.8, rng.integers(0, 4, (3, 200))
    ids = np.array([3, 1, 9])
    boxes, present = geo.boxes_from_segmentation(points, valid, seg, ids)
    assert boxes.shape == (3, 3, 6)
    for b in range(3):
        for k, object_id in enumerate(ids):
            members = points[b][valid[b] & (seg[b] == object_id)]
            assert present[b, k] == (len(members) > 0)
            if len(members):
                expected = np.concatenate([members.min(0), members.max(0)])
                np.testing.assert_allclose(boxes[b, k], expected)


def test_box_iou_hand_computed_values():
    unit = np.array([0, 0, 0, 1, 1, 1], np.float32)
    cases = [
        (unit, 1.0),  # identical
        (unit + [2, 0, 0, 2, 0, 0], 0.0),  # disjoint
        (unit + [0.5, 0, 0, 0.5, 0, 0], 1 / 3),  # half of each overlaps: 0.5 / 1.5
        (np.array([0, 0, 0, 0.5, 1, 1], np.float32), 0.5),  # half of `unit`, inside it
        (np.array([0, 0, 0, 2, 2, 2], np.float32), 1 / 8),  # contains `unit`
        (np.array([0.5, 0.5, 0.5, 0.5, 1, 1], np.float32), 0.0),  # zero volume
        (unit + [1, 0, 0, 1, 0, 0], 0.0),  # touching faces
    ]
    others = np.stack([box for box, _ in cases])
    expected = np.array([iou for _, iou in cases], np.float32)
    np.testing.assert_allclose(geo.box_iou(unit, others), expected, atol=1e-6)
    matrix = geo.box_iou_matrix(others, others)
    assert matrix.shape == (7, 7)
    np.testing.assert_allclose(matrix[0], expected, atol=1e-6)
    np.testing.assert_allclose(matrix, matrix.T, atol=1e-6)
    # Degenerate against degenerate and empty against empty: 0, not NaN.
    empty = np.array([np.inf] * 3 + [-np.inf] * 3, np.float32)
    assert float(geo.box_iou(others[5], others[5])) == 0.0
    assert float(geo.box_iou(empty, empty)) == 0.0 and float(geo.box_iou(empty, unit)) == 0.0


# -------------------------------------------------------------------------------- sampling


def test_fps_matches_numpy_reference_exactly():
    rng = np.random.default_rng(7)
    points = rng.uniform(-1, 1, (2, 300, 3)).astype(np.float32)
    valid = rng.random((2, 300)) < 0.7
    valid[1, :10] = False  # the deterministic start is the first *valid* point
    sample = ps.farthest_point_sampling(points, valid, 32)
    assert sample.indices.shape == (2, 32) and sample.count.tolist() == [32, 32]
    for b in range(2):
        assert sample.indices[b].tolist() == np_fps(points[b], valid[b], 32)


def test_fps_picks_spread_out_points():
    rng = np.random.default_rng(8)
    centres = np.array([[0, 0, 0], [5, 0, 0], [0, 5, 0], [0, 0, 5]], np.float32)
    points = (centres[:, None] + 0.01 * rng.normal(size=(4, 50, 3))).reshape(-1, 3)
    sample = ps.farthest_point_sampling(points, np.ones(200, bool), 4)
    assert sorted(np.asarray(sample.indices) // 50) == [0, 1, 2, 3]  # one per cluster
    random_start = ps.farthest_point_sampling(points, np.ones(200, bool), 4, jax.random.key(0))
    assert sorted(np.asarray(random_start.indices) // 50) == [0, 1, 2, 3]


def test_fps_reports_too_few_valid_points():
    rng = np.random.default_rng(9)
    points = rng.normal(size=(20, 3)).astype(np.float32)
    valid = np.zeros(20, bool)
    valid[[3, 8, 11, 15, 19]] = True
    sample = ps.farthest_point_sampling(points, valid, 8, jax.random.key(1))
    assert int(sample.count) == 5 and int(sample.available) == 5
    assert sample.valid.tolist() == [True] * 5 + [False] * 3
    indices = np.asarray(sample.indices)
    assert sorted(indices[:5]) == [3, 8, 11, 15, 19]  # every valid point once
    assert set(indices[5:]) <= set(indices[:5])  # padding repeats real points, never zeros
    nothing = ps.farthest_point_sampling(points, np.zeros(20, bool), 4)
    assert int(nothing.count) == 0 and not nothing.valid.any()


def test_voxel_downsample_one_point_per_occupied_voxel():
    rng = np.random.default_rng(10)
    points = rng.uniform(-0.5, 0.5, (2, 400, 3)).astype(np.float32)
    valid = rng.random((2, 400)) < 0.9
    sample = ps.voxel_downsample(points, valid, 0.25, 128)
    for b in range(2):
        reps, dist, cells = np_voxel_representatives(points[b], valid[b], 0.25)
        count = int(sample.count[b])
        assert count == int(sample.available[b]) == len(reps) < 128
        picked = np.asarray(sample.indices[b])
        assert valid[b][picked].all() and set(picked[count:]) <= set(picked[:count])
        # The same voxels in the same order, each represented by a point nearest its centroid
        # (a two-point voxel is a tie that rounding may break either way).
        np.testing.assert_array_equal(cells[picked[:count]], cells[reps])
        centroids = [points[b][valid[b] & np.all(cells == cells[i], -1)].mean(0) for i in reps]
        d2 = np.sum((points[b][picked[:count]] - np.array(centroids)) ** 2, axis=-1)
        np.testing.assert_allclose(d2, dist, atol=1e-6)
    # More occupied voxels than slots: an even stride of them, still one point per voxel.
    few = ps.voxel_downsample(points[0], valid[0], 0.25, 16)
    reps, _, cells = np_voxel_representatives(points[0], valid[0], 0.25)
    assert int(few.count) == 16 and int(few.available) == len(reps) and few.valid.all()
    stride = reps[np.arange(16) * len(reps) // 16]
    np.testing.assert_array_equal(cells[np.asarray(few.indices)], cells[stride])


def test_voxel_downsample_random_grid_offset():
    rng = np.random.default_rng(11)
    points = rng.uniform(-0.5, 0.5, (2, 400, 3)).astype(np.float32)
    valid = rng.random((2, 400)) < 0.9
    key = jax.random.key(3)
    offset = np.asarray(jax.random.uniform(key, (2, 3), jnp.float32)) * np.float32(0.25)
    assert (offset > 0).all() and (offset < 0.25).all()
    sample = ps.voxel_downsample(points, valid, 0.25, 128, key)
    for b in range(2):  # the voxels of the shifted grid, one valid point each
        reps, _, cells = np_voxel_representatives(points[b], valid[b], 0.25, offset[b])
        count = int(sample.count[b])
        assert count == len(reps)
        picked = np.asarray(sample.indices[b])
        assert valid[b][picked].all()
        np.testing.assert_array_equal(cells[picked[:count]], cells[reps])
    plain = ps.voxel_downsample(points, valid, 0.25, 128)
    assert not np.array_equal(plain.indices, sample.indices)
    again = ps.voxel_downsample(points, valid, 0.25, 128, key)
    np.testing.assert_array_equal(again.indices, sample.indices)


def test_gather_points_follows_sample_indices():
    values = np.arange(2 * 5 * 3).reshape(2, 5, 3)
    indices = np.array([[4, 0], [1, 1]])
    np.testing.assert_array_equal(
        ps.gather_points(values, indices), [[values[0, 4], values[0, 0]], [values[1, 1]] * 2]
    )
    assert ps.gather_points(values[..., 0], indices).tolist() == [[12, 0], [18, 18]]


# --------------------------------------------------------------------------- normalisation


def test_unit_sphere_normalisation_and_inverse():
    rng = np.random.default_rng(11)
    start = rng.normal(size=(2, 100, 3)).astype(np.float32) * 3 + 1
    goal = start + np.array([2.0, 0, 0], np.float32)
    mask = rng.random((2, 100)) < 0.8
    normalized, center, scale = geo.normalize_unit_sphere(start, mask)
    norms = np.linalg.norm(normalized, axis=-1)
    np.testing.assert_allclose(np.max(np.where(mask, norms, 0), axis=-1), 1.0, rtol=1e-6)
    restored = geo.denormalize_unit_sphere(normalized, center, scale)
    np.testing.assert_allclose(np.asarray(restored)[mask], start[mask], atol=1e-5)
    # Over the union of start and goal: both share one frame, the union's max norm is 1.
    union = np.concatenate([start, goal], axis=1)
    union_mask = np.concatenate([mask, mask], axis=1)
    a, center_a, scale_a = geo.normalize_unit_sphere(start, mask, union, union_mask)
    b, center_b, scale_b = geo.normalize_unit_sphere(goal, mask, union, union_mask)
    np.testing.assert_array_equal(center_a, center_b)
    np.testing.assert_array_equal(scale_a, scale_b)
    both = np.linalg.norm(np.concatenate([a, b], axis=1), axis=-1)
    np.testing.assert_allclose(np.max(np.where(union_mask, both, 0), axis=-1), 1.0, rtol=1e-6)
    shift = np.array([2.0, 0, 0]) / np.asarray(scale_a)[:, None]  # [2, 3]: goal = start + shift
    np.testing.assert_allclose(np.asarray(b - a)[mask], np.repeat(shift, mask.sum(1), 0), atol=1e-5)
    # One point: centred, scale 1, no NaN.
    single, _, scale = geo.normalize_unit_sphere(start[0], np.arange(100) == 3)
    assert float(scale) == 1.0 and np.all(np.asarray(single) == 0)


# ------------------------------------------------------------------ errors and portability


def test_shape_errors_name_the_argument():
    K, cam2world = geo.intrinsics_from_fovy(45.0, H, W), np.eye(4, dtype=np.float32)
    with pytest.raises(ValueError, match=r"K must have shape \[\.\.\., 3, 3\], got \(3, 4\)"):
        geo.depth_to_points(np.ones((H, W)), np.ones((3, 4)), cam2world)
    with pytest.raises(ValueError, match=r"cam2world must have shape \[\.\.\., 4, 4\]"):
        geo.project_points(np.ones((5, 3)), K, np.eye(3))
    with pytest.raises(ValueError, match=r"valid must have shape \[10\], got \(9,\)"):
        ps.farthest_point_sampling(np.ones((10, 3)), np.ones(9, bool), 4)
    with pytest.raises(ValueError, match=r"object_ids must have shape \[K\], got \(\)"):
        geo.boxes_from_segmentation(np.ones((10, 3)), np.ones(10, bool), np.ones(10), 1)
    with pytest.raises(ValueError, match="reference_points and reference_mask"):
        geo.normalize_unit_sphere(np.ones((10, 3)), np.ones(10, bool), np.ones((10, 3)))
    with pytest.raises(ValueError, match="box_max > box_min"):
        synthetic.make_scene([[0, 0, 0]], [[1, 0, 1]], [[1, 1, 1]])
    with pytest.raises(ValueError, match=r"box_ids must be >= 1"):
        synthetic.make_scene([[0, 0, 0]], [[1, 1, 1]], [[1, 1, 1]], box_ids=[0])


def _f32(*shape):
    return jax.ShapeDtypeStruct(shape, jnp.float32)


_CLOUD, _MASK = _f32(2, 100, 3), jax.ShapeDtypeStruct((2, 100), jnp.bool_)
_IDS, _K, _POSE = jax.ShapeDtypeStruct((2, 100), jnp.int32), _f32(2, 3, 3), _f32(2, 4, 4)
_OBJECTS, _IMAGE = jax.ShapeDtypeStruct((4,), jnp.int32), {"height": H, "width": W}
_LOWERING_CASES = {
    "intrinsics_from_fovy": (geo.intrinsics_from_fovy, (_f32(2),), _IMAGE),
    "look_at": (geo.look_at, (_f32(2, 3), _f32(3)), {}),
    "cam2world_from_mujoco": (geo.cam2world_from_mujoco, (_f32(2, 3), _f32(2, 9)), {}),
    "mujoco_from_cam2world": (geo.mujoco_from_cam2world, (_POSE,), {}),
    "camera_rays": (geo.camera_rays, (_K, _POSE), _IMAGE),
    "z_depth_from_ray_distance": (geo.z_depth_from_ray_distance, (_f32(2, H, W), _K), {}),
    "ray_distance_from_z_depth": (geo.ray_distance_from_z_depth, (_f32(2, H, W), _K), {}),
    "depth_to_points": (geo.depth_to_points, (_f32(2, H, W), _K, _POSE, 0.1, 5.0), {}),
    "project_points": (geo.project_points, (_CLOUD, _K, _POSE), {}),
    "fuse_views": (
        geo.fuse_views,
        (_f32(2, H, W), _K, _POSE, _f32(2, H, W, 3), jax.ShapeDtypeStruct((2, H, W), jnp.int32)),
        {},
    ),
    "boxes_from_segmentation": (geo.boxes_from_segmentation, (_CLOUD, _MASK, _IDS, _OBJECTS), {}),
    "box_iou": (geo.box_iou, (_f32(5, 6), _f32(5, 6)), {}),
    "box_iou_matrix": (geo.box_iou_matrix, (_f32(5, 6), _f32(7, 6)), {}),
    "normalize_unit_sphere": (geo.normalize_unit_sphere, (_CLOUD, _MASK, _CLOUD, _MASK), {}),
    "denormalize_unit_sphere": (geo.denormalize_unit_sphere, (_CLOUD, _f32(2, 3), _f32(2)), {}),
    "farthest_point_sampling": (ps.farthest_point_sampling, (_CLOUD, _MASK, 16), {}),
    "farthest_point_sampling_rng": (
        ps.farthest_point_sampling,
        (_CLOUD, _MASK),
        {"num_samples": 16, "rng": jax.random.key(0)},
    ),
    "voxel_downsample": (ps.voxel_downsample, (_CLOUD, _MASK, _f32(), 16), {}),
    "gather_points": (ps.gather_points, (_CLOUD, _IDS), {}),
    "render_boxes": (synthetic.render_boxes, (synthetic.demo_scene(), _K, _POSE), _IMAGE),
}


@pytest.mark.parametrize("name", sorted(_LOWERING_CASES))
def test_jitted_functions_lower_for_cpu_and_tpu(name):
    fn, args, kwargs = _LOWERING_CASES[name]
    assert set(assert_lowers(fn, *args, **kwargs)) == {"cpu", "tpu"}


def test_lifting_and_sampling_trace_once_for_repeated_shapes(box_views):
    K, cam2world, _, depth, seg = box_views
    traces = []

    def lift_and_sample(depth, seg, max_depth):
        traces.append(None)  # runs only while tracing
        cloud = geo.fuse_views(depth, K, cam2world, seg=seg, max_depth=max_depth)
        return ps.farthest_point_sampling(cloud.points, cloud.valid, 64).indices

    step = jax.jit(lift_and_sample)
    for i in range(3):
        step(depth + 0.01 * i, seg, 5.0 + i).block_until_ready()
    assert len(traces) == 1
