"""The 3D scene encoder: multi-view RGB-D -> a fixed number of world-frame point tokens.

A 2D CNN (or any pluggable backbone) turns each view into a feature map. In "3d" mode pixels on a
regular grid are lifted through depth and cameras into world-frame points (conventions of
`vla3d_jax.geometry`), their features are sampled bilinearly from the feature map, all views are
fused, and farthest-point sampling over the valid points keeps `num_points` per scene. Each token
gets a 3D position encoding: sinusoids of its integer voxel coordinates over the workspace bounds
(256 bins per axis, clamped), one third of the width per axis, added with a 0.1 scale.

"2d" mode is the paper's 2D baseline: no depth and no 3D position. The tokens are the views'
feature maps average-pooled to a fixed grid, with a sinusoidal (view, row, column) position, and
the outputs have the same shapes, so the rest of the model is unchanged.
"""

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax import geometry, synthetic
from vla3d_jax.point_sampling import farthest_point_sampling, gather_points, voxel_downsample
from vla3d_jax.tokens import BoxBounds, quantize

Backbone = Callable[[jax.Array], jax.Array]  # images [N, H, W, 3] in [-1, 1] -> [N, h, w, C]
_MODES = ("3d", "2d")
SAMPLERS = ("fps", "voxel")
_BACKBONES = ("cnn", "external")


class SceneTokens(NamedTuple):
    """What the encoder hands the Q-Former, N tokens per scene.

    In "3d" mode slots past `count` repeat real points (never zero padding) and are flagged
    invalid. In "2d" mode every token is valid and `points` holds its (view, row, column) grid
    coordinates, not metres.
    """

    features: jax.Array  # [B, N, C] token features, position encoding included
    points: jax.Array  # [B, N, 3] world-frame points, metres ("2d": grid coordinates)
    valid: jax.Array  # [B, N] bool
    count: jax.Array  # [B] int32 distinct real tokens: min(N, valid lifted pixels)
    colors: jax.Array  # [B, N, 3] float32 in [0, 1]: the token's pixel ("2d": its pooled cell)


@dataclasses.dataclass(frozen=True)
class Encoder3DConfig:
    """Scene encoder: views in, `num_points` tokens of width `feature_dim` out."""

    mode: str = "3d"  # "3d": lifted points with 3D positions; "2d": the paper's 2D baseline
    num_views: int = 2  # V camera views per scene
    height: int = 96  # H image rows
    width: int = 128  # W image columns
    num_points: int = 1024  # N tokens per scene (the Q-Former's keys)
    feature_dim: int = 256  # C token width (the Q-Former's encoder_width)
    backbone: str = "cnn"  # "cnn": the from-scratch CNN below; "external": a callable passed in
    backbone_channels: int = 0  # channels an external backbone returns (unused for "cnn")
    cnn_widths: tuple[int, ...] = (32, 64, 128)  # channels of each 3x3 conv stage
    cnn_strides: tuple[int, ...] = (2, 2, 2)  # stride of each stage
    # Pixels lifted per view lie on a grid of this stride (the pixel at the centre of each
    # block); 0 means the CNN's total stride, one point per feature cell. 1 lifts every pixel.
    lift_stride: int = 2
    bounds: BoxBounds = BoxBounds()  # workspace the voxel coordinates quantise
    num_voxel_bins: int = 256  # voxel bins per axis; coordinates clamp to [0, bins - 1]
    pos_scale: float = 0.1  # weight of the position encoding added to the features
    min_depth: float = 0.0  # a pixel is lifted only when min_depth < depth < max_depth
    max_depth: float = math.inf
    crop_to_bounds: bool = False  # also drop lifted points outside `bounds`
    # How the lifted points are cut to num_points: "fps" (farthest-point sampling, a loop of
    # num_points sequential picks) or "voxel" (one point per occupied voxel of edge voxel_size
    # metres, by a sort: no sequential loop, so far faster on every backend; in training its grid
    # is shifted by a random offset, in evaluation it is deterministic).
    sampler: str = "fps"
    voxel_size: float = 0.02
    dtype: str = "float32"  # compute dtype; parameters and geometry stay float32

    def __post_init__(self):
        if self.mode not in _MODES:
            raise ValueError(f"Encoder3DConfig.mode must be one of {_MODES}, got {self.mode!r}")
        if self.sampler not in SAMPLERS:
            raise ValueError(
                f"Encoder3DConfig.sampler must be one of {SAMPLERS}, got {self.sampler!r}"
            )
        if not self.voxel_size > 0:
            raise ValueError(f"Encoder3DConfig.voxel_size must be > 0, got {self.voxel_size}")
        if self.backbone not in _BACKBONES:
            raise ValueError(
                f"Encoder3DConfig.backbone must be one of {_BACKBONES}, got {self.backbone!r}"
            )
        for field in ("num_views", "height", "width", "num_points", "num_voxel_bins"):
            if getattr(self, field) < 1:
                raise ValueError(
                    f"Encoder3DConfig.{field} must be >= 1, got {getattr(self, field)}"
                )
        if self.feature_dim < 6:
            raise ValueError(f"Encoder3DConfig.feature_dim must be >= 6, got {self.feature_dim}")
        object.__setattr__(self, "cnn_widths", tuple(int(w) for w in self.cnn_widths))
        object.__setattr__(self, "cnn_strides", tuple(int(s) for s in self.cnn_strides))
        if self.backbone == "cnn":
            if not self.cnn_widths or len(self.cnn_widths) != len(self.cnn_strides):
                raise ValueError(
                    "Encoder3DConfig.cnn_widths and cnn_strides must be non-empty and of equal "
                    f"length, got {self.cnn_widths} and {self.cnn_strides}"
                )
            if min(self.cnn_widths) < 1 or min(self.cnn_strides) < 1:
                raise ValueError(
                    f"CNN widths and strides must be >= 1, got {self.cnn_widths}, "
                    f"{self.cnn_strides}"
                )
        elif self.backbone_channels < 1 or self.lift_stride < 1:
            raise ValueError(
                "an external backbone needs Encoder3DConfig.backbone_channels >= 1 and "
                f"lift_stride >= 1, got {self.backbone_channels} and {self.lift_stride}"
            )
        if self.lift_stride < 0:
            raise ValueError(f"Encoder3DConfig.lift_stride must be >= 0, got {self.lift_stride}")
        if not 0.0 <= self.min_depth < self.max_depth:
            raise ValueError(
                f"need 0 <= min_depth < max_depth, got {self.min_depth}, {self.max_depth}"
            )
        if self.mode == "2d" and self.num_points % self.num_views:
            raise ValueError(
                f"mode '2d' splits num_points={self.num_points} evenly over "
                f"num_views={self.num_views}: make it a multiple"
            )
        lifted = self.num_views * len(self._grid(self.height)) * len(self._grid(self.width))
        if self.mode == "3d" and lifted < self.num_points:
            raise ValueError(
                f"Encoder3DConfig.num_points={self.num_points} exceeds the {lifted} pixels lifted "
                f"per scene ({self.num_views} views at stride {self.pixel_stride}): lower "
                "num_points or lift_stride"
            )
        jnp.dtype(self.dtype)  # raises on an unknown dtype name

    def _grid(self, size: int) -> np.ndarray:
        """Indices of the lifted pixels along an image axis of `size` pixels."""
        return np.arange(self.pixel_stride // 2, size, self.pixel_stride)

    @property
    def channels(self) -> int:
        """Channels of the backbone's feature map."""
        return self.cnn_widths[-1] if self.backbone == "cnn" else self.backbone_channels

    @property
    def pixel_stride(self) -> int:
        """Stride of the grid of lifted pixels."""
        return self.lift_stride or math.prod(self.cnn_strides)

    @property
    def grid_2d(self) -> tuple[int, int]:
        """(rows, columns) of the pooled token grid per view in "2d" mode: the factorisation of
        num_points / num_views whose aspect is closest to the image's."""
        per_view = self.num_points // self.num_views
        pairs = [(r, per_view // r) for r in range(1, per_view + 1) if per_view % r == 0]
        aspect = math.log(self.height / self.width)
        return min(pairs, key=lambda p: (abs(math.log(p[0] / p[1]) - aspect), p[0]))

    def create(self, rngs: nnx.Rngs, backbone: Backbone | None = None) -> "Encoder3D":
        return Encoder3D(self, rngs=rngs, backbone=backbone)

    def inputs_spec(self, batch: int) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of the encoder's keyword inputs for `batch` scenes."""
        views = (batch, self.num_views)
        return {
            "rgb": jax.ShapeDtypeStruct(views + (self.height, self.width, 3), jnp.uint8),
            "depth": jax.ShapeDtypeStruct(views + (self.height, self.width), jnp.float32),
            "intrinsics": jax.ShapeDtypeStruct(views + (3, 3), jnp.float32),
            "cam2world": jax.ShapeDtypeStruct(views + (4, 4), jnp.float32),
        }

    def fake_inputs(self, batch: int, seed: int = 0) -> dict[str, jax.Array]:
        """`inputs_spec(batch)` filled with random box scenes seen from cameras around them."""
        rng = np.random.default_rng(seed)
        scenes, _ = synthetic.random_scenes(rng, batch, boxes_per_scene=3)
        angle = rng.uniform(0, 2 * np.pi, (batch, 1)) + np.arange(self.num_views) * (
            2 * np.pi / self.num_views
        )
        eyes = np.stack([0.7 * np.cos(angle), 0.7 * np.sin(angle), np.full_like(angle, 0.5)], -1)
        cam2world = geometry.look_at(eyes.astype(np.float32), np.array([0.0, 0.0, 0.05]))
        K = jnp.broadcast_to(
            geometry.intrinsics_from_fovy(50.0, self.height, self.width),
            cam2world.shape[:2] + (3, 3),
        )
        render = jax.vmap(synthetic.render_boxes, in_axes=(0, 0, 0, None, None))
        rgb, depth, _ = render(scenes, K, cam2world, self.height, self.width)
        rgb = jnp.round(rgb * 255).astype(jnp.uint8)
        return {"rgb": rgb, "depth": depth, "intrinsics": K, "cam2world": cam2world}


# -------------------------------------------------------------------------- position encoding


def sinusoid(positions: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """positions: [...] -> [..., dim]: interleaved (sin, cos) at geometric frequencies."""
    half = (dim + 1) // 2
    freqs = 1.0 / max_period ** (np.arange(half, dtype=np.float32) / half)
    angles = jnp.asarray(positions, jnp.float32)[..., None] * freqs
    pairs = jnp.stack([jnp.sin(angles), jnp.cos(angles)], axis=-1)
    return pairs.reshape(angles.shape[:-1] + (2 * half,))[..., :dim]


def position_encoding(coords: jax.Array, dim: int) -> jax.Array:
    """Per-axis sinusoids of integer coordinates [..., 3], concatenated -> [..., dim].

    Each axis gets dim // 3 channels; the dim % 3 channels left over are zero (as in the
    public 3D-LLM code), so `dim` need not divide by 3.
    """
    per_axis = dim // 3
    parts = [sinusoid(coords[..., a], per_axis) for a in range(3)]
    pad = jnp.zeros(coords.shape[:-1] + (dim - 3 * per_axis,), jnp.float32)
    return jnp.concatenate(parts + [pad], axis=-1)


def voxel_coordinates(points: jax.Array, bounds: BoxBounds, num_bins: int = 256) -> jax.Array:
    """World points [..., 3] -> integer voxel coordinates [..., 3] in [0, num_bins - 1].

    The same RT-1 binning as the `<loc>` tokens; points outside the bounds clamp to the edge.
    """
    bins, _ = quantize(points, bounds.lo, bounds.hi, num_bins)
    return bins


# ------------------------------------------------------------------------ static resampling


def _bilinear_matrix(sample_at: np.ndarray, image_size: int, map_size: int) -> np.ndarray:
    """[len(sample_at), map_size] weights that read a feature-map axis of `map_size` cells,
    covering `image_size` pixels, bilinearly at pixel indices `sample_at` (edges clamp)."""
    f = np.clip((sample_at + 0.5) * map_size / image_size - 0.5, 0, map_size - 1)
    lo = np.floor(f).astype(int)
    hi = np.minimum(lo + 1, map_size - 1)
    m = np.zeros((len(sample_at), map_size), np.float32)
    np.add.at(m, (np.arange(len(f)), lo), 1 - (f - lo))
    np.add.at(m, (np.arange(len(f)), hi), f - lo)
    return m


def _pool_matrix(size: int, bins: int) -> np.ndarray:
    """[bins, size] adaptive average pooling weights: bin i averages cells
    [floor(i * size / bins), ceil((i + 1) * size / bins))."""
    m = np.zeros((bins, size), np.float32)
    for i in range(bins):
        lo, hi = (i * size) // bins, -((-(i + 1) * size) // bins)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


# ---------------------------------------------------------------------------------- modules


class ConvBackbone(nnx.Module):
    """3x3 conv stages (conv -> LayerNorm over channels -> GELU), trained from scratch."""

    def __init__(self, cfg: Encoder3DConfig, *, rngs: nnx.Rngs):
        dtype = jnp.dtype(cfg.dtype)
        widths = (3,) + cfg.cnn_widths
        self.convs = nnx.List(
            nnx.Conv(a, b, (3, 3), strides=s, dtype=dtype, rngs=rngs)
            for a, b, s in zip(widths[:-1], widths[1:], cfg.cnn_strides, strict=True)
        )
        self.norms = nnx.List(nnx.LayerNorm(w, dtype=dtype, rngs=rngs) for w in cfg.cnn_widths)

    def __call__(self, images: jax.Array) -> jax.Array:
        """images: [N, H, W, 3] in [-1, 1] -> [N, h, w, C] with h = ceil(H / total stride)."""
        x = images
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = jax.nn.gelu(norm(conv(x)))
        return x


class Encoder3D(nnx.Module):
    """Views of a scene -> `SceneTokens` of `cfg.num_points` tokens, width `cfg.feature_dim`.

    `backbone` (for `cfg.backbone == "external"`) is any callable, an `nnx.Module` included,
    mapping images [N, H, W, 3] in [-1, 1] to feature maps [N, h, w, backbone_channels]: a
    pretrained 2D network can be plugged in there.
    """

    def __init__(self, cfg: Encoder3DConfig, *, rngs: nnx.Rngs, backbone: Backbone | None = None):
        self.cfg = cfg
        if cfg.backbone == "cnn":
            if backbone is not None:
                raise ValueError("a backbone callable needs Encoder3DConfig.backbone='external'")
            self.backbone = ConvBackbone(cfg, rngs=rngs)
        elif backbone is None:
            raise ValueError("Encoder3DConfig.backbone='external' needs a backbone callable")
        else:
            self.backbone = backbone
        dtype = jnp.dtype(cfg.dtype)
        self.proj = nnx.Linear(cfg.channels, cfg.feature_dim, dtype=dtype, rngs=rngs)
        self.norm = nnx.LayerNorm(cfg.feature_dim, dtype=dtype, rngs=rngs)

    def _check(self, name: str, x: jax.Array | None, tail: tuple[int, ...]) -> None:
        if x is None:
            raise ValueError(f"Encoder3D in mode {self.cfg.mode!r} needs {name}")
        geometry.check_shape(name, x, ("B", self.cfg.num_views) + tail, batch=False)

    def _feature_maps(self, rgb: jax.Array) -> jax.Array:
        """rgb: [B, V, H, W, 3] uint8 -> feature maps [B * V, h, w, C]."""
        cfg = self.cfg
        self._check("rgb", rgb, (cfg.height, cfg.width, 3))
        if rgb.dtype != jnp.uint8:
            raise ValueError(f"rgb must be uint8 (0..255), got {rgb.dtype}")
        images = rgb.reshape((-1,) + rgb.shape[2:]).astype(cfg.dtype) / 127.5 - 1.0
        maps = self.backbone(images)
        if maps.ndim != 4 or maps.shape[0] != images.shape[0] or maps.shape[-1] != cfg.channels:
            raise ValueError(
                f"the backbone must map images {images.shape} to [{images.shape[0]}, h, w, "
                f"{cfg.channels}], got {maps.shape}"
            )
        return maps.astype(cfg.dtype)

    def __call__(
        self,
        rgb: jax.Array,
        depth: jax.Array | None = None,
        intrinsics: jax.Array | None = None,
        cam2world: jax.Array | None = None,
        *,
        rng: jax.Array | None = None,
    ) -> SceneTokens:
        """rgb: [B, V, H, W, 3] uint8; depth: [B, V, H, W] metric z-depth (inf / 0: no return);
        intrinsics: [B, V, 3, 3]; cam2world: [B, V, 4, 4]. "2d" mode reads rgb only.

        `rng` randomises the first farthest-point pick per scene, or the voxel sampler's grid
        offset (training); None is deterministic (the first valid point; a zero offset).
        """
        cfg = self.cfg
        if cfg.mode == "2d":
            return self._tokens_2d(self._feature_maps(rgb), rgb)
        self._check("depth", depth, (cfg.height, cfg.width))
        self._check("intrinsics", intrinsics, (3, 3))
        self._check("cam2world", cam2world, (4, 4))
        return self._tokens_3d(self._feature_maps(rgb), rgb, depth, intrinsics, cam2world, rng)

    def _finish(self, features: jax.Array, coords: jax.Array) -> jax.Array:
        """Project [B, N, C_backbone] to the token width, normalise, add the position encoding
        of the integer coordinates [B, N, 3]."""
        x = self.norm(self.proj(features))
        pe = position_encoding(coords, self.cfg.feature_dim)
        return x + (self.cfg.pos_scale * pe).astype(x.dtype)

    def _tokens_3d(self, maps, rgb, depth, intrinsics, cam2world, rng) -> SceneTokens:
        cfg = self.cfg
        stride = cfg.pixel_stride
        rows, cols = cfg._grid(cfg.height), cfg._grid(cfg.width)
        batch, h, w = depth.shape[0], maps.shape[1], maps.shape[2]

        # Features at the lifted pixels: bilinear reads as two static matrix products.
        read_rows = _bilinear_matrix(rows, cfg.height, h).astype(maps.dtype)
        read_cols = _bilinear_matrix(cols, cfg.width, w).astype(maps.dtype)
        feats = jnp.einsum("nhwc,rh,sw->nrsc", maps, read_rows, read_cols)
        feats = feats.reshape(batch, -1, cfg.channels)  # [B, V*R*S, C], view-major like points

        # The sub-grid is a pinhole camera of its own: pixel i of it is pixel i*stride + offset.
        K = jnp.asarray(intrinsics, jnp.float32)
        offset = stride // 2 + 0.5
        scale = jnp.array([1.0 / stride, 1.0 / stride, 1.0], jnp.float32)[:, None]
        K_sub = K * scale
        K_sub = K_sub.at[..., 0, 2].set((K[..., 0, 2] - offset) / stride + 0.5)
        K_sub = K_sub.at[..., 1, 2].set((K[..., 1, 2] - offset) / stride + 0.5)
        depth_sub = jnp.asarray(depth, jnp.float32)[:, :, rows][:, :, :, cols]
        colors = rgb[:, :, rows][:, :, :, cols].reshape(batch, -1, 3)  # view-major like points
        cloud = geometry.fuse_views(
            depth_sub, K_sub, cam2world, min_depth=cfg.min_depth, max_depth=cfg.max_depth
        )
        valid = cloud.valid
        if cfg.crop_to_bounds:
            lo, hi = np.asarray(cfg.bounds.lo), np.asarray(cfg.bounds.hi)
            valid = valid & jnp.all((cloud.points >= lo) & (cloud.points <= hi), axis=-1)

        if cfg.sampler == "fps":
            picks = farthest_point_sampling(cloud.points, valid, cfg.num_points, rng)
        else:
            picks = voxel_downsample(cloud.points, valid, cfg.voxel_size, cfg.num_points, rng)
        points = gather_points(cloud.points, picks.indices)  # [B, N, 3]
        feats = gather_points(feats, picks.indices)
        colors = gather_points(colors, picks.indices).astype(jnp.float32) / 255.0
        coords = voxel_coordinates(points, cfg.bounds, cfg.num_voxel_bins)
        features = self._finish(feats, coords)
        return SceneTokens(features, points, picks.valid, picks.count, colors)

    def _tokens_2d(self, maps: jax.Array, rgb: jax.Array) -> SceneTokens:
        cfg = self.cfg
        batch = rgb.shape[0]
        gh, gw = cfg.grid_2d

        def pool(x: jax.Array) -> jax.Array:  # [N, h, w, C] -> [B, V*gh*gw, C]
            rows = _pool_matrix(x.shape[1], gh).astype(x.dtype)
            cols = _pool_matrix(x.shape[2], gw).astype(x.dtype)
            return jnp.einsum("nhwc,ih,jw->nijc", x, rows, cols).reshape(batch, -1, x.shape[-1])

        feats = pool(maps)
        colors = pool(rgb.reshape((-1,) + rgb.shape[2:]).astype(jnp.float32) / 255.0)
        grid = np.stack(
            np.meshgrid(np.arange(cfg.num_views), np.arange(gh), np.arange(gw), indexing="ij"), -1
        ).reshape(-1, 3)
        coords = jnp.broadcast_to(jnp.asarray(grid, jnp.int32), (batch,) + grid.shape)
        valid = jnp.ones((batch, cfg.num_points), bool)
        count = jnp.full((batch,), cfg.num_points, jnp.int32)
        features = self._finish(feats, coords)
        return SceneTokens(features, coords.astype(jnp.float32), valid, count, colors)
