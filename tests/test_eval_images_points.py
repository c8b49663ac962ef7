"""Goal metrics: PSNR / SSIM on RGB, depth RMSE over valid pixels, chunked Chamfer-L1."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vla3d_jax.eval import images, points
from vla3d_jax.testing import assert_lowers

# ------------------------------------------------------------------------------------- RGB


def test_psnr_closed_form_and_uint8_range():
    target = np.zeros((2, 8, 8, 3), np.float32)
    pred = np.full_like(target, 0.1)
    pred[1] = 0.2
    np.testing.assert_allclose(images.psnr(pred, target), [20.0, -10 * math.log10(0.04)], rtol=1e-5)
    as_bytes = images.psnr((pred * 255).round().astype(np.uint8), target.astype(np.uint8), 255.0)
    np.testing.assert_allclose(as_bytes, images.psnr(np.round(pred * 255) / 255, target), rtol=1e-5)
    with pytest.raises(ValueError, match="pass max_value=255.0"):
        images.psnr(target.astype(np.uint8), target.astype(np.uint8))
    with pytest.raises(ValueError, match=r"pred must be \[B, H, W, C\]"):
        images.psnr(target[0], target[0])


def gaussian_ssim_reference(a, b):
    """Textbook SSIM: 11-tap Gaussian (sigma 1.5), valid filtering, mean over pixels / channels."""
    x = np.arange(11) - 5
    w = np.exp(-0.5 * (x / 1.5) ** 2)
    w /= w.sum()

    def blur(z):
        z = np.apply_along_axis(lambda r: np.convolve(r, w, "valid"), 0, z)
        return np.apply_along_axis(lambda r: np.convolve(r, w, "valid"), 1, z)

    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = blur(a), blur(b)
    var_a, var_b = blur(a * a) - mu_a**2, blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    return np.mean(num / ((mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)))


def test_ssim_matches_the_gaussian_window_definition():
    rng = np.random.default_rng(0)
    a = rng.uniform(size=(1, 16, 20, 3)).astype(np.float64)
    b = np.clip(a + 0.1 * rng.normal(size=a.shape), 0, 1)
    got = images.ssim(a.astype(np.float32), b.astype(np.float32))
    assert got.shape == (1,)
    assert float(got[0]) == pytest.approx(gaussian_ssim_reference(a[0], b[0]), abs=1e-4)
    np.testing.assert_allclose(images.ssim(a, a), [1.0], atol=1e-5)
    # Constant images: only the luminance term is left, (2ab + c1) / (a^2 + b^2 + c1).
    flat = images.ssim(np.full((1, 12, 12, 1), 0.5), np.full((1, 12, 12, 1), 0.25))
    assert float(flat[0]) == pytest.approx((0.25 + 1e-4) / (0.3125 + 1e-4), rel=1e-5)
    with pytest.raises(ValueError, match="at least 11 x 11"):
        images.ssim(a[:, :8], a[:, :8])


def test_depth_rmse_excludes_and_counts_invalid_pixels():
    target = np.ones((2, 2, 3), np.float32)
    target[0, 0, 0] = np.inf  # no return
    target[0, 0, 1] = 0.0  # no return
    pred = target.copy()
    pred[0, 0, 0] = pred[0, 0, 1] = 7.0  # ignored: the target has no return there
    pred[0, 1] = [1.5, 1.0, 0.5]
    pred[0, 0, 2] = np.nan  # a bad prediction at a valid pixel
    target[1] = np.inf  # an image with no valid pixel at all
    out = images.depth_errors(pred, target)
    assert out["valid_pixels"].tolist() == [3, 0]
    assert out["no_return"].tolist() == [2, 6]
    assert out["bad_prediction"].tolist() == [1, 0]
    expected = math.sqrt((0.25 + 0.25) / 3)
    assert float(out["rmse"][0]) == pytest.approx(expected, rel=1e-6)
    assert math.isnan(float(out["rmse"][1]))
    assert float(out["mean_rmse"]) == pytest.approx(expected, rel=1e-6)
    assert float(out["pooled_rmse"]) == pytest.approx(expected, rel=1e-6)
    assert int(out["images_without_valid_pixels"]) == 1
    mask = np.zeros_like(target, bool)
    mask[0, 1] = True
    masked = images.depth_errors(pred, target, mask)
    assert masked["valid_pixels"].tolist() == [3, 0]
    assert float(masked["rmse"][0]) == pytest.approx(math.sqrt(0.5 / 3), rel=1e-6)


def test_image_metrics_lower():
    rgb = jax.ShapeDtypeStruct((2, 16, 16, 3), jnp.float32)
    depth = jax.ShapeDtypeStruct((2, 16, 16), jnp.float32)
    assert_lowers(images.psnr, rgb, rgb)
    assert_lowers(images.ssim, rgb, rgb)
    assert_lowers(images.depth_errors, depth, depth)


# ------------------------------------------------------------------------------------- Chamfer


def brute_chamfer(a, b, av, bv):
    a, b = a[av].astype(np.float64), b[bv].astype(np.float64)
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return (d.min(1).mean() + d.min(0).mean()) / 2


def test_chamfer_l1_closed_form_is_unsquared_and_two_way():
    a = np.zeros((1, 1, 3), np.float32)
    b = np.array([[[1.0, 0, 0], [0, 2.0, 0]]], np.float32)
    # a -> b: 1; b -> a: (1 + 2) / 2. Squared distances would give (1 + 2.5) / 2 instead.
    assert float(points.chamfer_l1(a, b)[0]) == pytest.approx(1.25)
    cloud = np.random.default_rng(1).normal(size=(2, 50, 3)).astype(np.float32)
    np.testing.assert_array_equal(points.chamfer_l1(cloud, cloud), [0.0, 0.0])


def test_chamfer_l1_chunked_masked_matches_brute_force():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(3, 37, 3)).astype(np.float32)
    b = rng.normal(size=(3, 23, 3)).astype(np.float32)
    av, bv = rng.uniform(size=(3, 37)) < 0.7, rng.uniform(size=(3, 23)) < 0.6
    a[~av] = 1e3  # masked points must not count, however near or far they are
    b[~bv] = 0.0
    expected = [brute_chamfer(a[i], b[i], av[i], bv[i]) for i in range(3)]
    for chunk in (8, 37, 100):
        got = points.chamfer_l1(a, b, av, bv, chunk=chunk)
        np.testing.assert_allclose(got, expected, rtol=1e-5)
    a_to_b, b_to_a = points.nearest_distances(a, b, av, bv, chunk=5)
    assert a_to_b.shape == (3, 37) and b_to_a.shape == (3, 23)
    d = np.linalg.norm(a[0][:, None] - b[0][bv[0]][None], axis=-1)
    np.testing.assert_allclose(np.asarray(a_to_b)[0], d.min(1), rtol=1e-5)


def test_chamfer_l1_empty_cloud_is_nan_and_bad_shapes_raise():
    a = np.zeros((2, 4, 3), np.float32)
    av = np.array([[True] * 4, [False] * 4])
    out = points.chamfer_l1(a, a, av, None)
    assert float(out[0]) == 0.0 and math.isnan(float(out[1]))
    with pytest.raises(ValueError, match=r"b must be \[B, N, 3\]"):
        points.chamfer_l1(a, a[0])
    with pytest.raises(ValueError, match="one batch size"):
        points.chamfer_l1(a, a[:1])
    with pytest.raises(ValueError, match="a_valid must be bool"):
        points.chamfer_l1(a, a, av.astype(np.int32))


def test_chamfer_l1_8192_points_stays_chunked_and_lowers():
    cloud = jax.ShapeDtypeStruct((1, 8192, 3), jnp.float32)
    compiled = points.chamfer_l1.trace(cloud, cloud).lower().compile()
    memory = compiled.memory_analysis()
    if memory is None:
        pytest.skip("this backend reports no memory analysis")
    assert memory.temp_size_in_bytes < 8192 * 8192 * 4 / 4  # a full float32 matrix is 268 MB
    assert_lowers(points.chamfer_l1, cloud, cloud)
    assert_lowers(points.nearest_distances, cloud, cloud)
