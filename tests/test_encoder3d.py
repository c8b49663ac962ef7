"""The 3D scene encoder: shapes, lifting onto the true surface of an analytic scene, fixed-N
sampling without fake points, the position encoding, the 2D baseline, and portability."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from vla3d_jax import geometry as geo
from vla3d_jax import synthetic
from vla3d_jax.models import encoder3d as enc
from vla3d_jax.models.qformer import QFormerConfig
from vla3d_jax.testing import assert_lowers
from vla3d_jax.tokens import BoxBounds

H, W = 24, 32
EYES = np.array([[0.45, -0.35, 0.35], [-0.45, 0.35, 0.35]], np.float32)
CFG = enc.Encoder3DConfig(
    num_views=2, height=H, width=W, num_points=64, feature_dim=20,
    cnn_widths=(8, 12), cnn_strides=(2, 2), lift_stride=2,
)  # fmt: skip
CFG_2D = dataclasses.replace(CFG, mode="2d")
CFG_VOXEL = dataclasses.replace(CFG, sampler="voxel", voxel_size=0.01)


def _forward(graphdef, state, inputs, rng=None):
    return nnx.merge(graphdef, state)(**inputs, rng=rng)


forward = jax.jit(_forward, static_argnums=0)


def split(cfg, seed=0):
    return nnx.split(cfg.create(nnx.Rngs(seed)))


@pytest.fixture(scope="module")
def views():
    """The demo scene seen from both EYES, as a batch of 2 identical scenes."""
    scene = synthetic.demo_scene()
    K = geo.intrinsics_from_fovy(45.0, H, W)
    cam2world = geo.look_at(EYES, np.array([0.0, 0.0, 0.05], np.float32))
    rgb, depth, _ = synthetic.render_boxes(scene, K, cam2world, H, W)
    inputs = {
        "rgb": jnp.round(rgb * 255).astype(jnp.uint8),
        "depth": depth,
        "intrinsics": jnp.broadcast_to(K, (2, 3, 3)),
        "cam2world": cam2world,
    }
    return scene, jax.tree.map(lambda x: jnp.stack([x, x]), inputs)


def surface_distance(points: np.ndarray, scene: synthetic.BoxScene) -> np.ndarray:
    """Distance of points [N, 3] to the nearest surface: the plane z = 0 or a box's faces."""
    lo, hi = np.asarray(scene.box_min), np.asarray(scene.box_max)
    q = np.maximum(lo - points[:, None], points[:, None] - hi)  # [N, boxes, 3]
    box = np.abs(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
    return np.minimum(np.abs(points[:, 2]), box.min(-1))


# ------------------------------------------------------------------------------------ shapes


@pytest.mark.parametrize("cfg", [CFG, CFG_2D], ids=["3d", "2d"])
def test_shapes_from_spec(cfg):
    graphdef, state = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    out = jax.eval_shape(lambda s, x: _forward(graphdef, s, x), state, cfg.inputs_spec(3))
    n, c = cfg.num_points, cfg.feature_dim
    assert out.features.shape == (3, n, c) and out.features.dtype == jnp.float32
    assert out.points.shape == (3, n, 3) and out.valid.shape == (3, n) and out.count.shape == (3,)
    assert out.valid.dtype == jnp.bool_


def test_config_errors():
    with pytest.raises(ValueError, match="mode"):
        enc.Encoder3DConfig(mode="3D")
    with pytest.raises(ValueError, match="multiple"):
        enc.Encoder3DConfig(mode="2d", num_views=3, num_points=100)
    with pytest.raises(ValueError, match="backbone_channels"):
        enc.Encoder3DConfig(backbone="external")
    with pytest.raises(ValueError, match="cnn_widths"):
        enc.Encoder3DConfig(cnn_widths=(8, 16), cnn_strides=(2,))
    with pytest.raises(ValueError, match="exceeds the 384 pixels lifted"):
        dataclasses.replace(CFG, num_points=385)
    with pytest.raises(ValueError, match="sampler must be one of"):
        dataclasses.replace(CFG, sampler="random")
    with pytest.raises(ValueError, match="voxel_size must be > 0"):
        dataclasses.replace(CFG_VOXEL, voxel_size=0.0)


def test_fake_inputs_follow_the_spec():
    fake, spec = CFG.fake_inputs(2), CFG.inputs_spec(2)
    assert {k: (v.shape, v.dtype) for k, v in fake.items()} == {
        k: (v.shape, v.dtype) for k, v in spec.items()
    }
    assert np.isfinite(np.asarray(fake["depth"])).mean() > 0.5


def test_bad_inputs_are_named(views):
    _, inputs = views
    model = nnx.eval_shape(lambda: CFG.create(nnx.Rngs(0)))  # errors come before any compute
    with pytest.raises(ValueError, match="uint8"):
        model(**{**inputs, "rgb": inputs["rgb"].astype(jnp.float32)})
    with pytest.raises(ValueError, match="depth"):
        model(**{**inputs, "depth": inputs["depth"][:, :1]})
    with pytest.raises(ValueError, match="needs depth"):
        model(inputs["rgb"])


# ---------------------------------------------------------------------------------- lifting


@pytest.mark.parametrize("cfg", [CFG, CFG_VOXEL], ids=["fps", "voxel"])
def test_lifted_points_lie_on_the_true_surface(views, cfg):
    scene, inputs = views
    out = forward(*split(cfg), inputs)
    points, valid = np.asarray(out.points[0]), np.asarray(out.valid[0])
    assert valid.all() and int(out.count[0]) == cfg.num_points  # the plane fills every pixel
    assert surface_distance(points, scene).max() < 1e-4
    assert np.sum(points[:, 2] > 0.02) >= 3  # the boxes are sampled, not just the floor
    # Each point is exactly the full-resolution lift of one pixel of the stride-2 grid.
    full, _ = geo.depth_to_points(
        inputs["depth"][0], inputs["intrinsics"][0], inputs["cam2world"][0]
    )
    grid = np.asarray(full).reshape(2, H, W, 3)[:, 1::2, 1::2].reshape(-1, 3)
    nearest = np.min(np.linalg.norm(points[:, None] - grid[None], axis=-1), axis=-1)
    assert nearest.max() < 1e-5
    # Both views contribute.
    view = np.argmin(np.linalg.norm(points[:, None] - grid[None], axis=-1), axis=-1) // (H * W // 4)
    assert set(view.tolist()) == {0, 1}


@pytest.mark.parametrize("cfg", [CFG, CFG_VOXEL], ids=["fps", "voxel"])
def test_fewer_valid_pixels_than_points_gives_no_fake_points(views, cfg):
    _, inputs = views
    depth = np.full((2, 2, H, W), np.inf, np.float32)
    keep = [(0, 1, 3), (0, 9, 21), (0, 15, 5), (1, 7, 7), (1, 21, 29)]  # on the stride-2 grid
    for v, r, c in keep:
        depth[0, v, r, c] = np.asarray(inputs["depth"])[0, v, r, c]
    depth[1, :, :, :] = 0.0  # scene 1 has no return at all
    out = forward(*split(cfg), {**inputs, "depth": jnp.asarray(depth)})
    assert out.count.tolist() == [len(keep), 0]
    assert out.valid[0].sum() == len(keep) and not out.valid[1].any()
    K, c2w = np.asarray(inputs["intrinsics"][0]), np.asarray(inputs["cam2world"][0])
    full, _ = geo.depth_to_points(depth[0], K, c2w)
    true = np.stack([np.asarray(full)[v, r * W + c] for v, r, c in keep])
    points = np.asarray(out.points[0])
    # Every slot, the invalid repeats included, holds one of the real points (none at 0).
    d = np.linalg.norm(points[:, None] - true[None], axis=-1)
    assert d.min(-1).max() < 1e-6
    assert set(np.argmin(d[: len(keep)], -1).tolist()) == set(range(len(keep)))
    feats = np.asarray(out.features[0])
    repeats = np.min(np.abs(feats[len(keep) :, None] - feats[None, : len(keep)]).max(-1), -1)
    assert repeats.max() < 1e-6  # padding slots repeat real tokens' features


def test_crop_to_bounds_keeps_the_workspace_only(views):
    _, inputs = views
    bounds = BoxBounds(lo=(-0.2, -0.2, -0.01), hi=(0.2, 0.2, 0.3))
    cfg = dataclasses.replace(CFG, crop_to_bounds=True, bounds=bounds)
    out = forward(*split(cfg), inputs)
    points = np.asarray(out.points)[np.asarray(out.valid)]
    assert len(points) > 0
    assert np.all(points >= np.array(bounds.lo)) and np.all(points <= np.array(bounds.hi))


def test_random_start_changes_the_sample_not_the_surface(views):
    scene, inputs = views
    graphdef, state = split(CFG)
    a = forward(graphdef, state, inputs, jax.random.key(1))
    b = forward(graphdef, state, inputs, jax.random.key(2))
    assert not np.allclose(a.points, b.points)
    assert surface_distance(np.asarray(a.points[0]), scene).max() < 1e-4
    graphdef, state = split(CFG_VOXEL)  # the voxel sampler: a random grid offset per scene
    a = forward(graphdef, state, inputs, jax.random.key(1))
    b = forward(graphdef, state, inputs, jax.random.key(2))
    assert not np.allclose(a.points, b.points)
    assert surface_distance(np.asarray(a.points[0]), scene).max() < 1e-4
    np.testing.assert_array_equal(
        a.points, forward(graphdef, state, inputs, jax.random.key(1)).points
    )


# ------------------------------------------------------------------------- position encoding


def test_position_encoding_shape_values_and_padding():
    coords = jnp.array([[0, 7, 255], [3, 3, 3]])
    pe = np.asarray(enc.position_encoding(coords, 20))  # 6 channels per axis, 2 left over
    assert pe.shape == (2, 20)
    np.testing.assert_array_equal(pe[:, 18:], 0.0)
    freqs = 1.0 / 10_000 ** (np.arange(3) / 3)
    for a in range(3):
        angles = float(coords[0, a]) * freqs
        expected = np.stack([np.sin(angles), np.cos(angles)], -1).reshape(-1)
        np.testing.assert_allclose(pe[0, 6 * a : 6 * a + 6], expected, atol=1e-5)
    np.testing.assert_allclose(pe[1, :6], pe[1, 6:12])  # same coordinate, same code per axis


def test_voxel_coordinates_clamp_to_the_bins():
    bounds = BoxBounds(lo=(-0.5, -0.5, 0.0), hi=(0.5, 0.5, 1.0))
    points = jnp.array([[-0.5, 0.5, 0.0], [-3.0, 9.0, -1.0], [0.0, 0.0, 0.5]])
    bins = np.asarray(enc.voxel_coordinates(points, bounds))
    np.testing.assert_array_equal(bins[0], [0, 255, 0])
    np.testing.assert_array_equal(bins[1], [0, 255, 0])  # outside: clamped to the edges
    np.testing.assert_array_equal(bins[2], [128, 128, 128])


def test_position_encoding_is_added_with_its_scale(views):
    _, inputs = views
    with_pe = forward(*split(CFG), inputs)
    without = forward(*split(dataclasses.replace(CFG, pos_scale=0.0)), inputs)
    np.testing.assert_allclose(with_pe.points, without.points)
    coords = enc.voxel_coordinates(with_pe.points, CFG.bounds)
    expected = 0.1 * enc.position_encoding(coords, CFG.feature_dim)
    np.testing.assert_allclose(with_pe.features - without.features, expected, atol=1e-5)
    assert np.abs(expected).max() > 0.05


# ---------------------------------------------------------------------------------- 2D mode


def test_2d_mode_ignores_depth_and_3d_mode_does_not(views):
    _, inputs = views
    other = {**inputs, "depth": inputs["depth"] * 1.3}
    graphdef, state = split(CFG_2D)
    a, b = forward(graphdef, state, inputs), forward(graphdef, state, other)
    np.testing.assert_array_equal(a.features, b.features)
    assert a.valid.all() and a.count.tolist() == [CFG.num_points] * 2
    gh, gw = CFG_2D.grid_2d
    assert gh * gw * CFG.num_views == CFG.num_points
    np.testing.assert_array_equal(a.points[0, gh * gw], [1, 0, 0])  # (view, row, col)
    graphdef, state = split(CFG)
    a, b = forward(graphdef, state, inputs), forward(graphdef, state, other)
    assert np.abs(np.asarray(a.features - b.features)).max() > 1e-3


def test_external_backbone():
    def backbone(images):  # [N, H, W, 3] -> [N, H/4, W/4, 6], a fixed pretrained stand-in
        pooled = jax.lax.reduce_window(
            images, 0.0, jax.lax.add, (1, 4, 4, 1), (1, 4, 4, 1), "VALID"
        )
        return jnp.concatenate([pooled, -pooled], axis=-1) / 16

    cfg = dataclasses.replace(CFG, backbone="external", backbone_channels=6)

    def shapes(cfg):  # traces the plugged-in callable
        graphdef, state = nnx.split(cfg.create(nnx.Rngs(0), backbone=backbone))
        return jax.eval_shape(lambda s, x: _forward(graphdef, s, x), state, cfg.inputs_spec(1))

    assert shapes(cfg).features.shape == (1, CFG.num_points, CFG.feature_dim)
    with pytest.raises(ValueError, match="backbone must map"):
        shapes(dataclasses.replace(cfg, backbone_channels=5))
    with pytest.raises(ValueError, match="needs a backbone"):
        cfg.create(nnx.Rngs(0))


# ------------------------------------------------------------------------------ portability


@pytest.mark.parametrize("cfg", [CFG, CFG_2D, CFG_VOXEL], ids=["3d", "2d", "3d-voxel"])
def test_encoder_and_qformer_forward_lowers(cfg):
    qcfg = QFormerConfig(
        num_queries=4, width=16, depth=2, num_heads=2, mlp_dim=32,
        encoder_width=cfg.feature_dim, out_width=12,
    )  # fmt: skip
    enc_def, enc_state = nnx.split(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0))))
    q_def, q_state = nnx.split(nnx.eval_shape(lambda: qcfg.create(nnx.Rngs(0))))

    def scene_embeddings(enc_state, q_state, inputs, rng):
        tokens = nnx.merge(enc_def, enc_state)(**inputs, rng=rng)
        return nnx.merge(q_def, q_state)(tokens.features, tokens.valid, rng=rng)

    rng = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    assert_lowers(scene_embeddings, enc_state, q_state, cfg.inputs_spec(2), rng)
    out = jax.eval_shape(scene_embeddings, enc_state, q_state, cfg.inputs_spec(2), rng)
    assert out.shape == (2, 4, 12)
