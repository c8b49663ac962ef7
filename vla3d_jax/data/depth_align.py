"""Depth for video without depth: a monocular estimator (supplied by the user) gives relative
depth per frame, each with its own unknown scale; optical flow finds the static background, and
per-frame scales are solved so that the background's depth agrees across frames (the alignment
step of the 3D-VLA data pipeline).

Assumes a static camera (or one that moves by well under a pixel between frames): "static" is
decided per pixel position, so a panning camera leaves too little background to align and the
solver raises. Host-side numpy + OpenCV; nothing here is jitted.
"""

import dataclasses
from typing import Literal, Protocol

import cv2
import numpy as np


class DepthEstimator(Protocol):
    """A monocular depth network: RGB uint8 [H, W, 3] -> relative depth float32 [H, W].

    Larger is farther and values are > 0 (inf for sky / no surface). A network that predicts
    disparity (inverse depth, e.g. MiDaS) must be wrapped to return its reciprocal. None ships
    with this package: weights come from the user.
    """

    def __call__(self, rgb: np.ndarray) -> np.ndarray: ...


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """How static background is found and scales are solved."""

    flow: Literal["dis", "farneback"] = "dis"  # OpenCV dense optical flow method
    static_flow_px: float = 0.5  # flow magnitude (pixels per frame) below which a pixel is static
    static_intensity: float = 10.0  # grey-level change (of 255) below which a pixel is static
    window: int = 4  # each frame is compared with up to this many earlier frames
    min_static_fraction: float = 0.02  # pairs sharing fewer static pixels give no constraint
    huber_delta: float = 0.02  # log-scale residual (~2%) past which a pair is down-weighted
    iterations: int = 10  # iteratively reweighted least-squares steps

    def __post_init__(self):
        if self.flow not in ("dis", "farneback"):
            raise ValueError(f"flow must be 'dis' or 'farneback', got {self.flow!r}")
        for name in ("static_flow_px", "static_intensity", "huber_delta"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.window < 1 or self.iterations < 1:
            raise ValueError(
                f"window and iterations must be >= 1, got {self.window}, {self.iterations}"
            )
        if not 0 < self.min_static_fraction < 1:
            raise ValueError(
                f"min_static_fraction must lie in (0, 1), got {self.min_static_fraction}"
            )


@dataclasses.dataclass(frozen=True, eq=False)
class DepthFromVideo:
    """Estimated, aligned depth for sources without a depth sensor. The result is relative: frame
    0 keeps the estimator's scale times `metric_scale` (metres per estimator unit, if known, e.g.
    from a measured camera-to-table distance); say so when publishing numbers."""

    estimator: DepthEstimator
    align: AlignConfig = AlignConfig()
    metric_scale: float = 1.0  # metres per unit of frame 0's estimated depth

    def __post_init__(self):
        if not callable(self.estimator):
            raise ValueError(f"estimator must be callable, got {type(self.estimator).__name__}")
        if not self.metric_scale > 0:
            raise ValueError(f"metric_scale must be > 0, got {self.metric_scale}")


def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)


def _flow(prev: np.ndarray, cur: np.ndarray, method: str) -> np.ndarray:
    if method == "dis":
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        return dis.calc(prev, cur, None)
    return cv2.calcOpticalFlowFarneback(prev, cur, None, 0.5, 3, 15, 3, 5, 1.2, 0)


def static_masks(rgb: np.ndarray, cfg: AlignConfig = AlignConfig()) -> np.ndarray:
    """Pixels static between consecutive frames: bool [F, H, W], entry t for frames t-1 -> t
    (entry 0 is all True). Static = small flow both ways and little change in intensity.

    rgb: uint8 [F, H, W, 3].
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected uint8 [F, H, W, 3], got {rgb.dtype} {list(rgb.shape)}")
    grey = [_grey(f) for f in rgb]
    masks = np.ones(rgb.shape[:3], bool)
    for t in range(1, len(grey)):
        fwd = _flow(grey[t - 1], grey[t], cfg.flow)
        bwd = _flow(grey[t], grey[t - 1], cfg.flow)
        small = (np.linalg.norm(fwd, axis=-1) < cfg.static_flow_px) & (
            np.linalg.norm(bwd, axis=-1) < cfg.static_flow_px
        )
        change = np.abs(grey[t].astype(np.int16) - grey[t - 1].astype(np.int16))
        masks[t] = small & (change < cfg.static_intensity)
    return masks


def _pair_constraints(depth: np.ndarray, masks: np.ndarray, cfg: AlignConfig):
    """(i, j, c): log s_j - log s_i = c from the median log ratio over pixels static i..j."""
    frames, pixels = depth.shape[0], depth[0].size
    valid = np.isfinite(depth) & (depth > 0)
    logd = np.log(np.where(valid, depth, 1.0))
    pairs = []
    for j in range(1, frames):
        still = np.ones(depth.shape[1:], bool)
        for i in range(j - 1, max(-1, j - 1 - cfg.window), -1):
            still &= masks[i + 1]  # static over every step between i and j
            use = still & valid[i] & valid[j]
            if use.sum() >= cfg.min_static_fraction * pixels:
                pairs.append((i, j, float(np.median(logd[i][use] - logd[j][use]))))
    return pairs


def solve_scales(frames: int, pairs: list[tuple[int, int, float]], cfg: AlignConfig) -> np.ndarray:
    """Per-frame log scales x [F] (x_0 = 0) with x_j - x_i ~= c for each pair (i, j, c): least
    squares, reweighted (Huber) so that a few inconsistent pairs do not pull the solution."""
    linked = {0}
    for _ in range(frames):
        linked |= {j for i, j, _ in pairs if i in linked} | {i for i, j, _ in pairs if j in linked}
    missing = sorted(set(range(frames)) - linked)
    if missing:
        raise ValueError(
            f"frames {missing} share too little static background with frame 0 to align their "
            "depth scale (moving camera, or a scene that is all motion?)"
        )
    if frames == 1:
        return np.zeros(1)
    A = np.zeros((len(pairs), frames))
    b = np.array([c for _, _, c in pairs])
    for row, (i, j, _) in enumerate(pairs):
        A[row, i], A[row, j] = -1.0, 1.0
    A = A[:, 1:]  # x_0 = 0 is fixed
    weights = np.ones(len(pairs))
    for _ in range(cfg.iterations):
        sw = np.sqrt(weights)[:, None]
        x, *_ = np.linalg.lstsq(A * sw, b * sw[:, 0], rcond=None)
        resid = np.abs(A @ x - b)
        weights = np.minimum(1.0, cfg.huber_delta / np.maximum(resid, 1e-12))
    return np.concatenate([[0.0], x])


def align_depth_scales(
    rgb: np.ndarray, depth: np.ndarray, cfg: AlignConfig = AlignConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Rescale per-frame relative depth so that the static background agrees with frame 0.

    rgb: uint8 [F, H, W, 3]; depth: [F, H, W] > 0 (inf = no return). Returns the aligned depth
    float32 [F, H, W] = scales[t] * depth[t] and the scales float64 [F] (scales[0] = 1).
    """
    depth = np.asarray(depth, np.float32)
    if depth.shape != rgb.shape[:3]:
        raise ValueError(f"depth: expected shape {list(rgb.shape[:3])}, got {list(depth.shape)}")
    if np.isnan(depth).any() or (depth <= 0).any():
        raise ValueError("depth: relative depth must be > 0 or inf, got NaN or non-positive values")
    masks = static_masks(rgb, cfg)
    scales = np.exp(solve_scales(depth.shape[0], _pair_constraints(depth, masks, cfg), cfg))
    return (depth * scales[:, None, None].astype(np.float32)).astype(np.float32), scales


def estimate_video_depth(rgb: np.ndarray, cfg: DepthFromVideo) -> tuple[np.ndarray, np.ndarray]:
    """Run the estimator on every frame, align the scales, apply `metric_scale`.

    rgb: uint8 [F, H, W, 3]. Returns depth float32 [F, H, W] and the alignment scales [F].
    """
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: expected uint8 [F, H, W, 3], got {rgb.dtype} {list(rgb.shape)}")
    rel = []
    for t, frame in enumerate(rgb):
        d = np.asarray(cfg.estimator(frame), np.float32)
        if d.shape != frame.shape[:2]:
            raise ValueError(
                f"estimator returned shape {list(d.shape)} for frame {t}, "
                f"expected {list(frame.shape[:2])}"
            )
        if np.isnan(d).any() or (d <= 0).any():
            raise ValueError(f"estimator returned NaN or non-positive depth for frame {t}")
        rel.append(d)
    aligned, scales = align_depth_scales(rgb, np.stack(rel), cfg.align)
    return aligned * np.float32(cfg.metric_scale), scales
