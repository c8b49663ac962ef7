"""Depth-scale alignment: a static textured background plane and a large moving object; each
frame's depth is multiplied by an unknown random scale, and the alignment must recover them."""

import cv2
import numpy as np
import pytest

from vla3d_jax.data.depth_align import (
    AlignConfig,
    DepthFromVideo,
    align_depth_scales,
    estimate_video_depth,
    static_masks,
)

H, W, FRAMES = 72, 96, 8


def _texture(rng, h, w):
    noise = rng.uniform(0, 255, (h, w)).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), 1.5)


def _sequence(seed=0):
    """rgb uint8 [F, H, W, 3], true depth [F, H, W], object mask [F, H, W]: a tilted background
    plane and a textured square covering over half the image that slides right 2 px per frame
    and approaches the camera, so an alignment that ignores motion is pulled off."""
    rng = np.random.default_rng(seed)
    bg = _texture(rng, H, W)
    fg = _texture(rng, H, 80)
    rows = np.arange(H, dtype=np.float32)[:, None]
    plane = np.broadcast_to(1.5 + 0.5 * rows / H, (H, W))
    rgb, depth, obj = [], [], []
    for t in range(FRAMES):
        img, d, m = bg.copy(), plane.copy(), np.zeros((H, W), bool)
        x0 = 4 + 2 * t
        img[4:68, x0 : x0 + 64] = fg[4:68, 8 : 8 + 64]  # the texture moves with the object
        d[4:68, x0 : x0 + 64] = 0.9 * 0.93**t
        m[4:68, x0 : x0 + 64] = True
        rgb.append(np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, -1))
        depth.append(d)
        obj.append(m)
    return np.stack(rgb), np.stack(depth).astype(np.float32), np.stack(obj)


def test_static_masks_find_background_not_object():
    rgb, _, obj = _sequence()
    masks = static_masks(rgb)
    assert masks.shape == (FRAMES, H, W) and masks[0].all()
    # The background is static away from the object (flow smooths over ~8 px at a motion
    # boundary, which only shrinks the mask); the object is not.
    near = np.stack([cv2.dilate(o.astype(np.uint8), np.ones((17, 17), np.uint8)) for o in obj])
    bg = (near[1:] == 0) & (near[:-1] == 0)
    assert masks[1:][bg].mean() > 0.9
    assert masks[1:][obj[1:] & obj[:-1]].mean() < 0.1


@pytest.mark.parametrize("flow", ["dis", "farneback"])
def test_recovers_random_scales(flow):
    rgb, depth, obj = _sequence()
    rng = np.random.default_rng(1)
    true = rng.uniform(0.5, 2.0, FRAMES)
    noise = np.exp(rng.normal(0, 0.01, depth.shape)).astype(np.float32)
    observed = depth * true[:, None, None].astype(np.float32) * noise
    aligned, scales = align_depth_scales(rgb, observed, AlignConfig(flow=flow))
    want = true[0] / true  # frame 0 keeps its own scale
    np.testing.assert_allclose(scales, want, rtol=0.02)
    assert scales[0] == 1.0
    # Background depth now agrees with frame 0's across frames.
    bg = ~obj.any(0)
    np.testing.assert_allclose(
        np.median(aligned[:, bg] / aligned[0, bg], axis=1), np.ones(FRAMES), rtol=0.02
    )
    # The object covers most of the image, so a plain median over all pixels would be wrong:
    # this is what makes the test sensitive to the background mask.
    naive = np.exp(np.median(np.log(observed[0]) - np.log(observed), axis=(1, 2)))
    assert np.abs(naive / want - 1).max() > 0.05


def test_estimate_video_depth_with_estimator_and_metric_scale():
    rgb, depth, _ = _sequence()
    true = np.linspace(1.0, 1.6, FRAMES)
    calls = []

    def estimator(frame):  # a fake network whose output scale drifts per frame
        t = len(calls)
        calls.append(frame.shape)
        match = np.flatnonzero((rgb == frame).all(axis=(1, 2, 3)))
        return depth[match[0]] * np.float32(true[t])

    out, scales = estimate_video_depth(rgb, DepthFromVideo(estimator, metric_scale=2.0))
    assert len(calls) == FRAMES and out.dtype == np.float32
    np.testing.assert_allclose(scales, true[0] / true, rtol=0.02)
    np.testing.assert_allclose(out[0], 2.0 * depth[0] * true[0], rtol=1e-5)


def test_bad_inputs_raise():
    rgb, depth, _ = _sequence()
    with pytest.raises(ValueError, match="NaN or non-positive"):
        align_depth_scales(rgb, np.where(depth > 1.8, 0.0, depth))
    with pytest.raises(ValueError, match="expected shape"):
        align_depth_scales(rgb, depth[:, :10])
    with pytest.raises(ValueError, match="estimator returned shape"):
        estimate_video_depth(rgb, DepthFromVideo(lambda f: np.ones((3, 3), np.float32)))
    # A scene that is all motion leaves nothing to align to.
    shuffled = np.random.default_rng(0).integers(0, 255, rgb.shape, dtype=np.uint8)
    with pytest.raises(ValueError, match="too little static background"):
        align_depth_scales(shuffled, depth)
    with pytest.raises(ValueError, match="flow"):
        AlignConfig(flow="lucas")
