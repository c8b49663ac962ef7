"""Fréchet distance on closed forms, feature statistics, and the FID / CLIP / P-FID networks
(real layouts checked abstractly; tiny random networks for shapes and safetensors round trips)."""

import jax
import numpy as np
import pytest
import scipy.linalg
from flax import nnx

from vla3d_jax.eval import features
from vla3d_jax.eval.features import clip, inception, pointnet2
from vla3d_jax.eval.frechet import FeatureStats, frechet_distance, frechet_distance_from_stats
from vla3d_jax.testing import assert_lowers, tiny_feature_configs


def random_spd(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T / d + 0.1 * np.eye(d)


def num_params(model):
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


# --------------------------------------------------------------------------------- Fréchet


def test_frechet_distance_closed_forms():
    rng = np.random.default_rng(0)
    mu, sigma = rng.normal(size=5), random_spd(rng, 5)
    assert frechet_distance(mu, sigma, mu, sigma) == pytest.approx(0.0, abs=1e-9)
    a, b = np.array([1.0, 4.0, 0.25]), np.array([4.0, 1.0, 1.0])
    mu1, mu2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    expected = 1 + 4 + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)  # |dmu|^2 + sum (sqrt a - sqrt b)^2
    assert frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(expected)
    # 1-D: (m1 - m2)^2 + (s1 - s2)^2 with standard deviations s.
    one_d = frechet_distance([0.5], [[9.0]], [-1.5], [[4.0]])
    assert one_d == pytest.approx(2.0**2 + (3.0 - 2.0) ** 2)


def test_frechet_distance_matches_the_sqrtm_formula():
    rng = np.random.default_rng(1)
    s1, s2 = random_spd(rng, 8), random_spd(rng, 8)  # they do not commute
    mu1, mu2 = rng.normal(size=8), rng.normal(size=8)
    root = scipy.linalg.sqrtm(s1 @ s2).real
    expected = np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * np.trace(root)
    assert frechet_distance(mu1, s1, mu2, s2) == pytest.approx(expected, rel=1e-9)
    # Rank-deficient covariances (fewer samples than dimensions) stay finite and non-negative.
    low = np.outer(mu1, mu1)
    assert frechet_distance(mu1, low, mu2, s2) >= 0.0


def test_frechet_distance_rejects_bad_statistics():
    eye = np.eye(3)
    with pytest.raises(ValueError, match="feature sizes differ"):
        frechet_distance(np.zeros(3), eye, np.zeros(2), np.eye(2))
    with pytest.raises(ValueError, match="symmetric"):
        frechet_distance(np.zeros(3), np.triu(np.ones((3, 3))), np.zeros(3), eye)
    with pytest.raises(ValueError, match=r"need mu \[D\] and sigma \[D, D\]"):
        frechet_distance(np.zeros(3), np.eye(2), np.zeros(3), eye)
    with pytest.raises(ValueError, match="finite"):
        frechet_distance(np.full(3, np.nan), eye, np.zeros(3), eye)


def test_feature_stats_accumulate_exactly(tmp_path):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(23, 4)) * 3 + 100.0  # a large mean: a naive sum of squares would drift
    stats = FeatureStats.empty(4)
    for part in np.split(x, [1, 8, 15]):
        stats = stats.update(part)
    assert stats.count == 23
    np.testing.assert_allclose(stats.mean, x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats.covariance, np.cov(x, rowvar=False), rtol=1e-9)
    whole = FeatureStats.from_features(x)
    assert frechet_distance_from_stats(stats, whole) == pytest.approx(0.0, abs=1e-9)
    stats.save(tmp_path / "stats.npz")
    mu, sigma = FeatureStats.load(tmp_path / "stats.npz")
    np.testing.assert_allclose(sigma, stats.covariance)
    np.testing.assert_allclose(mu, stats.mean)
    with pytest.raises(ValueError, match="at least 2 samples"):
        _ = FeatureStats.from_features(x[:1]).covariance
    with pytest.raises(ValueError, match="row 1 is not"):
        FeatureStats.from_features(np.array([[0.0, 1.0], [np.inf, 0.0]]))
    with pytest.raises(ValueError, match="feature sizes differ"):
        stats.merge(FeatureStats.empty(3))


# --------------------------------------------------------------------------------- real layouts


def test_default_configs_are_the_real_networks():
    fid_net = nnx.eval_shape(
        lambda: inception.InceptionV3(inception.InceptionConfig(), rngs=nnx.Rngs(0))
    )
    assert num_params(fid_net) == 21_785_568  # torchvision Inception-v3 without aux head and fc
    assert inception.InceptionConfig().feature_dim == 2048
    spec = inception.InceptionConfig().inputs_spec(2)
    assert nnx.eval_shape(lambda m, x: m(x), fid_net, spec).shape == (2, 2048)
    clip_net = nnx.eval_shape(lambda: clip.CLIP(clip.CLIPConfig(), rngs=nnx.Rngs(0)))
    assert num_params(clip_net) == 151_277_313  # OpenAI ViT-B/32
    images, tokens = clip.CLIPConfig().inputs_spec(2)
    assert nnx.eval_shape(lambda m, x: m.encode_image(x), clip_net, images).shape == (2, 512)
    assert nnx.eval_shape(lambda m, t: m.encode_text(t), clip_net, tokens).shape == (2, 512)
    original = pointnet2.PointNet2Config(width_mult=1)
    pn = nnx.eval_shape(lambda: pointnet2.PointNet2(original, rngs=nnx.Rngs(0)))
    assert num_params(pn) == 1_475_688  # yanx27 pointnet2_cls_ssg, xyz only, 40 classes
    assert pointnet2.PointNet2Config().feature_dim == 512  # Point-E's width_mult 2


def test_reports_without_weights_carry_no_number():
    rng = np.random.default_rng(3)
    images = rng.uniform(size=(2, 8, 8, 3))
    for report in (
        features.fid(images, images),
        features.clip_similarity(images, images),
        features.p_fid(rng.normal(size=(2, 16, 3)), rng.normal(size=(2, 16, 3))),
    ):
        assert report.value is None and report.reason.startswith(features.NO_WEIGHTS)
        with pytest.raises(ValueError, match="no weights supplied"):
            float(report)


# --------------------------------------------------------------------------------- tiny networks

TINY = tiny_feature_configs()
TINY_INCEPTION, TINY_CLIP, TINY_POINTNET = TINY["inception"], TINY["clip"], TINY["pointnet"]


def write(tmp_path, name, tensors):
    path = tmp_path / f"{name}.safetensors"
    features.save_safetensors(tensors, path)
    return path


def test_inception_shapes_determinism_and_round_trip(tmp_path):
    model = TINY_INCEPTION.create(nnx.Rngs(0))
    apply, state = features.pure_apply(model)
    x = np.asarray(TINY_INCEPTION.fake_inputs(4, jax.random.key(0)))
    y = np.asarray(apply(state, x))
    assert y.shape == (4, TINY_INCEPTION.feature_dim) and np.isfinite(y).all()
    assert np.abs(y[0] - y[1]).max() > 0  # features depend on the image
    np.testing.assert_array_equal(apply(state, x), y)
    again, other = TINY_INCEPTION.create(nnx.Rngs(0)), TINY_INCEPTION.create(nnx.Rngs(1))
    np.testing.assert_array_equal(features.pure_apply(again)[0](nnx.state(again), x), y)
    assert np.abs(np.asarray(features.pure_apply(other)[0](nnx.state(other), x)) - y).max() > 0

    tensors = features.export_layout(model, inception.layout(model))
    assert tensors["Conv2d_1a_3x3.conv.weight"].shape == (2, 3, 3, 3)  # torch [out, in, kh, kw]
    extras = {
        "fc.weight": np.zeros((3, 3)),
        "Mixed_5b.branch1x1.bn.num_batches_tracked": np.zeros(()),
    }
    path = write(tmp_path, "inception", tensors | extras)
    loaded = inception.load(path, TINY_INCEPTION)
    np.testing.assert_allclose(features.pure_apply(loaded)[0](nnx.state(loaded), x), y, rtol=1e-6)

    report = features.fid(x, x[::-1], path, TINY_INCEPTION, batch_size=4)
    assert report.name == "FID" and report.num_samples == (4, 4)
    assert report.value == pytest.approx(0.0, abs=1e-6)  # the same set, reordered
    other_images = np.clip(x[:, ::-1] * 0.5, 0, 1)
    assert features.fid(x, other_images, path, TINY_INCEPTION, batch_size=4).value > 0
    assert_lowers(apply, state, x)


def test_weights_errors_name_the_file_and_tensors(tmp_path):
    model = TINY_INCEPTION.create(nnx.Rngs(0))
    tensors = features.export_layout(model, inception.layout(model))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        inception.load(tmp_path / "missing.safetensors", TINY_INCEPTION)
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(features.WeightsError, match="not a readable safetensors file"):
        inception.load(garbage, TINY_INCEPTION)
    partial = {k: v for k, v in tensors.items() if k != "Mixed_7c.branch_pool.conv.weight"}
    path = write(tmp_path, "partial", partial | {"head.weight": np.zeros(2)})
    with pytest.raises(features.WeightsError, match="missing Mixed_7c.branch_pool.conv.weight"):
        inception.load(path, TINY_INCEPTION)
    with pytest.raises(features.WeightsError, match="unexpected head.weight"):
        inception.load(path, TINY_INCEPTION)
    wide = dict(tensors, **{"Conv2d_1a_3x3.bn.weight": np.ones(5, np.float32)})
    with pytest.raises(features.WeightsError, match=r"'Conv2d_1a_3x3.bn.weight' has shape \(5,\)"):
        inception.load(write(tmp_path, "wide", wide), TINY_INCEPTION)


def openai_to_hf(tensors):
    """The inverse renaming, written independently of clip.hf_to_openai."""
    out = {}
    top = {v: k for k, v in clip._HF_TOP.items()}
    block = {v: k for k, v in clip._HF_BLOCK.items()}
    for name, value in tensors.items():
        if name in top:
            out[top[name]] = value
        elif name == "visual.proj":
            out["visual_projection.weight"] = value.T
        elif name == "text_projection":
            out["text_projection.weight"] = value.T
        else:
            tower = "vision" if name.startswith("visual.") else "text"
            rest = name.removeprefix("visual.").removeprefix("transformer.resblocks.")
            layer, module = rest.split(".", 1)
            prefix = f"{tower}_model.encoder.layers.{layer}"
            if module.startswith("attn.in_proj_"):
                leaf = module.removeprefix("attn.in_proj_")
                for part, chunk in zip("qkv", np.split(value, 3), strict=True):
                    out[f"{prefix}.self_attn.{part}_proj.{leaf}"] = chunk
            else:
                module, leaf = module.rsplit(".", 1)
                out[f"{prefix}.{block[module]}.{leaf}"] = value
    return out


def test_clip_shapes_round_trips_and_similarity(tmp_path):
    model = TINY_CLIP.create(nnx.Rngs(0))
    encode_image, state = features.pure_apply(model, "encode_image")
    encode_text, _ = features.pure_apply(model, "encode_text")
    images, tokens = map(np.asarray, TINY_CLIP.fake_inputs(3, jax.random.key(0)))
    a, t = np.asarray(encode_image(state, images)), np.asarray(encode_text(state, tokens))
    assert a.shape == t.shape == (3, 16) and np.isfinite(a).all() and np.isfinite(t).all()
    # Causal text tower: tokens after the EOT change nothing.
    padded = tokens.copy()
    padded[0, -1] = 7
    np.testing.assert_allclose(encode_text(state, padded)[0], t[0], rtol=1e-5, atol=1e-6)
    # Any input size is resized and centre-cropped to the tower's resolution.
    wide = jax.image.resize(images, (3, 40, 56, 3), "bilinear")
    assert encode_image(state, wide).shape == (3, 16)

    tensors = features.export_layout(model, clip.layout(model))
    assert tensors["visual.transformer.resblocks.0.attn.in_proj_weight"].shape == (96, 32)
    for name, naming in (("openai", tensors), ("hf", openai_to_hf(tensors))):
        path = write(tmp_path, name, naming)
        loaded = clip.load(path, TINY_CLIP)
        np.testing.assert_allclose(
            features.pure_apply(loaded, "encode_image")[0](nnx.state(loaded), images), a, rtol=1e-5
        )
        np.testing.assert_allclose(
            features.pure_apply(loaded, "encode_text")[0](nnx.state(loaded), tokens), t, rtol=1e-5
        )
    same = features.clip_similarity(images, images, path, TINY_CLIP)
    assert same.value == pytest.approx(1.0, abs=1e-6) and same.num_samples == (3, 3)
    text = features.clip_similarity(images, tokens, path, TINY_CLIP)
    cosine = np.sum(a * t, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(t, axis=-1)
    assert text.value == pytest.approx(float(cosine.mean()), abs=1e-5)
    assert_lowers(encode_image, state, images)
    assert_lowers(encode_text, state, tokens)


def test_pointnet2_shapes_round_trip_and_p_fid(tmp_path):
    model = TINY_POINTNET.create(nnx.Rngs(0))
    apply, state = features.pure_apply(model)
    clouds = np.asarray(TINY_POINTNET.fake_inputs(4, jax.random.key(0), num_points=64))
    y = np.asarray(apply(state, clouds))
    assert y.shape == (4, TINY_POINTNET.feature_dim) and np.isfinite(y).all()
    np.testing.assert_array_equal(apply(state, clouds), y)
    # Centred and scaled first: a moved and scaled cloud has the same features.
    np.testing.assert_allclose(apply(state, clouds * 3.0 + 5.0), y, rtol=1e-4, atol=1e-5)
    log_probs, _ = features.pure_apply(model, "log_probs")
    np.testing.assert_allclose(np.exp(log_probs(state, clouds)).sum(-1), 1.0, rtol=1e-5)

    tensors = features.export_layout(model, pointnet2.layout(model))
    assert tensors["sa1.mlp_convs.0.weight"].shape == (8, 3, 1, 1)  # torch Conv2d 1x1
    path = write(tmp_path, "pointnet", tensors | {"bn1.num_batches_tracked": np.zeros(())})
    loaded = pointnet2.load(path, TINY_POINTNET)
    np.testing.assert_allclose(
        features.pure_apply(loaded)[0](nnx.state(loaded), clouds), y, rtol=1e-5
    )
    report = features.p_fid(clouds, clouds[::-1], path, TINY_POINTNET, batch_size=4)
    assert report.value == pytest.approx(0.0, abs=1e-6) and report.num_samples == (4, 4)
    moved = np.roll(clouds, 1, axis=1) + np.asarray([[[0.0, 0.0, 0.3]]]) * clouds[:, :1]
    stats = FeatureStats.from_features(apply(state, moved))
    expected = features.p_fid(clouds, moved, path, TINY_POINTNET, batch_size=4).value
    assert expected > 0
    from_stats = features.p_fid(clouds, stats, path, TINY_POINTNET, batch_size=4)
    pair = features.p_fid(clouds, (stats.mean, stats.covariance), path, TINY_POINTNET, 4)
    assert from_stats.value == pytest.approx(expected) and pair.value == pytest.approx(expected)
    assert pair.num_samples == (4,)
    with pytest.raises(ValueError, match="P >= 32"):
        apply(state, clouds[:, :16])
    assert_lowers(apply, state, clouds)
    assert_lowers(log_probs, state, clouds)


def test_ball_query_takes_lowest_indices_within_radius():
    xyz = np.random.default_rng(4).uniform(size=(1, 50, 3)).astype(np.float32)
    idx = np.asarray(pointnet2.ball_query(0.3, 6, xyz, xyz[:, :4]))
    d = np.linalg.norm(xyz[0, :4, None] - xyz[0, None], axis=-1)
    for row, dist in zip(idx[0], d, strict=True):
        within = np.flatnonzero(dist <= 0.3)[:6]
        np.testing.assert_array_equal(row[: len(within)], within)
        assert np.all(row[len(within) :] == within[0])
    fps = np.asarray(pointnet2.farthest_point_sample(xyz, 3, np.zeros(1, np.int32)))[0]
    assert fps[0] == 0 and fps[1] == np.argmax(np.sum((xyz[0] - xyz[0, 0]) ** 2, -1))
