"""Inception-v3 in the FID network's layout (pytorch-fid's `FIDInception*` blocks), pool3 features.

The layout is torchvision's Inception-v3 without the auxiliary head and the classifier, with
pytorch-fid's changes for the TF FID weights: the average pools in the A, C and first E blocks
exclude padding from their counts, and the last E block pools its branch with a max. Inputs in
[0, 1] are resized to 299 x 299 (bilinear, half-pixel centres, no antialiasing: torch's
`interpolate(..., align_corners=False)`) and scaled to [-1, 1]; the 2048-d pool3 feature is the
global average of the last block.

Weights: a safetensors file of the torch `state_dict` (pytorch-fid's `pt_inception-2015-12-05`
or torchvision's `inception_v3` converted with `safetensors.torch.save_file`), names such as
`Conv2d_1a_3x3.conv.weight`, `Mixed_5b.branch5x5_1.bn.running_var`. `fc.*`, `AuxLogits.*` and
`*.num_batches_tracked` are ignored. torchvision's ImageNet weights give different numbers from
the FID weights (which the FID literature uses); the file decides.
"""

import dataclasses
import os
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import ArrayLike

from vla3d_jax.eval.features import (
    NO_WEIGHTS,
    FeatureMetric,
    derived_layout,
    frechet_metric,
    host_init,
    load_layout,
    pure_apply,
    read_safetensors,
)


@dataclasses.dataclass(frozen=True)
class InceptionConfig:
    """Inception-v3 for FID. The defaults are the real network (2048-d pool3 features)."""

    width_scale: float = 1.0  # multiplies every channel count; below 1 only for tiny test networks
    image_size: int = 299  # inputs are resized to this square size first; at least 75
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        if not 0 < self.width_scale <= 1:
            raise ValueError(f"width_scale must be in (0, 1], got {self.width_scale}")
        if not isinstance(self.image_size, int) or self.image_size < 75:
            raise ValueError(f"image_size must be an int >= 75, got {self.image_size!r}")
        jnp.dtype(self.dtype)

    def ch(self, channels: int) -> int:
        return max(1, round(channels * self.width_scale))

    @property
    def feature_dim(self) -> int:
        return self.ch(320) + 4 * self.ch(384) + self.ch(192)

    def create(self, rngs: nnx.Rngs) -> "InceptionV3":
        """Random weights (for tests); real use loads them with `load`."""
        return host_init(lambda: InceptionV3(self, rngs=nnx.Rngs(0)), rngs)

    def inputs_spec(self, batch: int) -> jax.ShapeDtypeStruct:
        """Images [B, H, W, 3] float32 in [0, 1] (any H, W; they are resized)."""
        return jax.ShapeDtypeStruct((batch, self.image_size, self.image_size, 3), jnp.float32)

    def fake_inputs(self, batch: int, rng: jax.Array) -> jax.Array:
        spec = self.inputs_spec(batch)
        return jax.random.uniform(rng, spec.shape, spec.dtype)


class ConvBN(nnx.Module):
    """torchvision's BasicConv2d: bias-free conv, batch norm (eps 1e-3, running stats), ReLU."""

    def __init__(self, cin, cout, kernel, stride=1, padding=0, *, dtype, rngs: nnx.Rngs):
        kernel = (kernel, kernel) if isinstance(kernel, int) else kernel
        pad = (padding, padding) if isinstance(padding, int) else padding
        self.conv = nnx.Conv(
            cin,
            cout,
            kernel,
            stride,
            padding=((pad[0], pad[0]), (pad[1], pad[1])),
            use_bias=False,
            dtype=dtype,
            rngs=rngs,
        )
        self.bn = nnx.BatchNorm(
            cout, use_running_average=True, epsilon=1e-3, dtype=dtype, rngs=rngs
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [B, H, W, Cin] -> [B, H', W', Cout]."""
        return jax.nn.relu(self.bn(self.conv(x)))


def _avg_pool_3x3(x: jax.Array) -> jax.Array:
    return nnx.avg_pool(x, (3, 3), (1, 1), padding=((1, 1), (1, 1)), count_include_pad=False)


def _max_pool_3x3(x: jax.Array, stride: int = 2) -> jax.Array:
    pad = ((1, 1), (1, 1)) if stride == 1 else "VALID"
    return nnx.max_pool(x, (3, 3), (stride, stride), padding=pad)


class InceptionA(nnx.Module):
    def __init__(self, cfg: InceptionConfig, cin: int, pool: int, *, rngs: nnx.Rngs):
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.branch1x1 = ConvBN(cin, c(64), 1, **kw)
        self.branch5x5_1 = ConvBN(cin, c(48), 1, **kw)
        self.branch5x5_2 = ConvBN(c(48), c(64), 5, padding=2, **kw)
        self.branch3x3dbl_1 = ConvBN(cin, c(64), 1, **kw)
        self.branch3x3dbl_2 = ConvBN(c(64), c(96), 3, padding=1, **kw)
        self.branch3x3dbl_3 = ConvBN(c(96), c(96), 3, padding=1, **kw)
        self.branch_pool = ConvBN(cin, c(pool), 1, **kw)
        self.out = c(64) + c(64) + c(96) + c(pool)

    def __call__(self, x):
        b5 = self.branch5x5_2(self.branch5x5_1(x))
        b3 = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        pool = self.branch_pool(_avg_pool_3x3(x))
        return jnp.concatenate([self.branch1x1(x), b5, b3, pool], -1)


class InceptionB(nnx.Module):
    def __init__(self, cfg: InceptionConfig, cin: int, *, rngs: nnx.Rngs):
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.branch3x3 = ConvBN(cin, c(384), 3, stride=2, **kw)
        self.branch3x3dbl_1 = ConvBN(cin, c(64), 1, **kw)
        self.branch3x3dbl_2 = ConvBN(c(64), c(96), 3, padding=1, **kw)
        self.branch3x3dbl_3 = ConvBN(c(96), c(96), 3, stride=2, **kw)
        self.out = c(384) + c(96) + cin

    def __call__(self, x):
        b3 = self.branch3x3dbl_3(self.branch3x3dbl_2(self.branch3x3dbl_1(x)))
        return jnp.concatenate([self.branch3x3(x), b3, _max_pool_3x3(x)], -1)


class InceptionC(nnx.Module):
    def __init__(self, cfg: InceptionConfig, cin: int, c7: int, *, rngs: nnx.Rngs):
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        c7 = c(c7)
        row, col = dict(padding=(0, 3)), dict(padding=(3, 0))
        self.branch1x1 = ConvBN(cin, c(192), 1, **kw)
        self.branch7x7_1 = ConvBN(cin, c7, 1, **kw)
        self.branch7x7_2 = ConvBN(c7, c7, (1, 7), **row, **kw)
        self.branch7x7_3 = ConvBN(c7, c(192), (7, 1), **col, **kw)
        self.branch7x7dbl_1 = ConvBN(cin, c7, 1, **kw)
        self.branch7x7dbl_2 = ConvBN(c7, c7, (7, 1), **col, **kw)
        self.branch7x7dbl_3 = ConvBN(c7, c7, (1, 7), **row, **kw)
        self.branch7x7dbl_4 = ConvBN(c7, c7, (7, 1), **col, **kw)
        self.branch7x7dbl_5 = ConvBN(c7, c(192), (1, 7), **row, **kw)
        self.branch_pool = ConvBN(cin, c(192), 1, **kw)
        self.out = 4 * c(192)

    def __call__(self, x):
        b7 = self.branch7x7_3(self.branch7x7_2(self.branch7x7_1(x)))
        d = x
        for k in range(1, 6):
            d = getattr(self, f"branch7x7dbl_{k}")(d)
        pool = self.branch_pool(_avg_pool_3x3(x))
        return jnp.concatenate([self.branch1x1(x), b7, d, pool], -1)


class InceptionD(nnx.Module):
    def __init__(self, cfg: InceptionConfig, cin: int, *, rngs: nnx.Rngs):
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.branch3x3_1 = ConvBN(cin, c(192), 1, **kw)
        self.branch3x3_2 = ConvBN(c(192), c(320), 3, stride=2, **kw)
        self.branch7x7x3_1 = ConvBN(cin, c(192), 1, **kw)
        self.branch7x7x3_2 = ConvBN(c(192), c(192), (1, 7), padding=(0, 3), **kw)
        self.branch7x7x3_3 = ConvBN(c(192), c(192), (7, 1), padding=(3, 0), **kw)
        self.branch7x7x3_4 = ConvBN(c(192), c(192), 3, stride=2, **kw)
        self.out = c(320) + c(192) + cin

    def __call__(self, x):
        b3 = self.branch3x3_2(self.branch3x3_1(x))
        b7 = x
        for k in range(1, 5):
            b7 = getattr(self, f"branch7x7x3_{k}")(b7)
        return jnp.concatenate([b3, b7, _max_pool_3x3(x)], -1)


class InceptionE(nnx.Module):
    """`max_pool`: pytorch-fid's second E block pools its pool branch with a max."""

    def __init__(self, cfg: InceptionConfig, cin: int, max_pool: bool, *, rngs: nnx.Rngs):
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.max_pool = max_pool
        self.branch1x1 = ConvBN(cin, c(320), 1, **kw)
        self.branch3x3_1 = ConvBN(cin, c(384), 1, **kw)
        self.branch3x3_2a = ConvBN(c(384), c(384), (1, 3), padding=(0, 1), **kw)
        self.branch3x3_2b = ConvBN(c(384), c(384), (3, 1), padding=(1, 0), **kw)
        self.branch3x3dbl_1 = ConvBN(cin, c(448), 1, **kw)
        self.branch3x3dbl_2 = ConvBN(c(448), c(384), 3, padding=1, **kw)
        self.branch3x3dbl_3a = ConvBN(c(384), c(384), (1, 3), padding=(0, 1), **kw)
        self.branch3x3dbl_3b = ConvBN(c(384), c(384), (3, 1), padding=(1, 0), **kw)
        self.branch_pool = ConvBN(cin, c(192), 1, **kw)
        self.out = c(320) + 4 * c(384) + c(192)

    def __call__(self, x):
        b3 = self.branch3x3_1(x)
        b3 = jnp.concatenate([self.branch3x3_2a(b3), self.branch3x3_2b(b3)], -1)
        d = self.branch3x3dbl_2(self.branch3x3dbl_1(x))
        d = jnp.concatenate([self.branch3x3dbl_3a(d), self.branch3x3dbl_3b(d)], -1)
        pooled = _max_pool_3x3(x, stride=1) if self.max_pool else _avg_pool_3x3(x)
        return jnp.concatenate([self.branch1x1(x), b3, d, self.branch_pool(pooled)], -1)


class InceptionV3(nnx.Module):
    """Images [B, H, W, 3] in [0, 1] -> pool3 features [B, feature_dim]."""

    def __init__(self, cfg: InceptionConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        c, kw = cfg.ch, dict(dtype=jnp.dtype(cfg.dtype), rngs=rngs)
        self.Conv2d_1a_3x3 = ConvBN(3, c(32), 3, stride=2, **kw)
        self.Conv2d_2a_3x3 = ConvBN(c(32), c(32), 3, **kw)
        self.Conv2d_2b_3x3 = ConvBN(c(32), c(64), 3, padding=1, **kw)
        self.Conv2d_3b_1x1 = ConvBN(c(64), c(80), 1, **kw)
        self.Conv2d_4a_3x3 = ConvBN(c(80), c(192), 3, **kw)
        self.Mixed_5b = InceptionA(cfg, c(192), 32, rngs=rngs)
        self.Mixed_5c = InceptionA(cfg, self.Mixed_5b.out, 64, rngs=rngs)
        self.Mixed_5d = InceptionA(cfg, self.Mixed_5c.out, 64, rngs=rngs)
        self.Mixed_6a = InceptionB(cfg, self.Mixed_5d.out, rngs=rngs)
        self.Mixed_6b = InceptionC(cfg, self.Mixed_6a.out, 128, rngs=rngs)
        self.Mixed_6c = InceptionC(cfg, self.Mixed_6b.out, 160, rngs=rngs)
        self.Mixed_6d = InceptionC(cfg, self.Mixed_6c.out, 160, rngs=rngs)
        self.Mixed_6e = InceptionC(cfg, self.Mixed_6d.out, 192, rngs=rngs)
        self.Mixed_7a = InceptionD(cfg, self.Mixed_6e.out, rngs=rngs)
        self.Mixed_7b = InceptionE(cfg, self.Mixed_7a.out, max_pool=False, rngs=rngs)
        self.Mixed_7c = InceptionE(cfg, self.Mixed_7b.out, max_pool=True, rngs=rngs)

    def __call__(self, images: jax.Array) -> jax.Array:
        """images: [B, H, W, 3] in [0, 1] -> [B, feature_dim] float32."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B, H, W, 3], got shape {images.shape}")
        size = self.cfg.image_size
        x = images.astype(jnp.float32)
        if x.shape[1:3] != (size, size):
            x = jax.image.resize(x, (x.shape[0], size, size, 3), "bilinear", antialias=False)
        x = (2.0 * x - 1.0).astype(jnp.dtype(self.cfg.dtype))
        x = self.Conv2d_2b_3x3(self.Conv2d_2a_3x3(self.Conv2d_1a_3x3(x)))
        x = self.Conv2d_4a_3x3(self.Conv2d_3b_1x1(_max_pool_3x3(x)))
        x = _max_pool_3x3(x)
        for name in ("5b", "5c", "5d", "6a", "6b", "6c", "6d", "6e", "7a", "7b", "7c"):
            x = getattr(self, f"Mixed_{name}")(x)
        return jnp.mean(x.astype(jnp.float32), axis=(1, 2))


def layout(model: InceptionV3) -> dict[str, tuple[tuple[Any, ...], str]]:
    """torch name -> (our variable path, transform) for every variable of the network."""
    return derived_layout(model)


def _ignored(name: str) -> bool:
    return name.startswith(("fc.", "AuxLogits.")) or name.endswith(".num_batches_tracked")


def load(weights_path: str | os.PathLike, cfg: InceptionConfig | None = None) -> InceptionV3:
    """The network with weights from a safetensors file in torchvision / pytorch-fid naming."""
    cfg = cfg or InceptionConfig()
    tensors = read_safetensors(weights_path)
    model = nnx.eval_shape(lambda: InceptionV3(cfg, rngs=nnx.Rngs(0)))
    load_layout(
        model, layout(model), tensors, f"Inception-v3 weights {str(weights_path)!r}", _ignored
    )
    return model


def fid(
    images: ArrayLike,
    reference: Any,
    weights_path: str | os.PathLike | None,
    cfg: InceptionConfig | None = None,
    batch_size: int = 50,
) -> FeatureMetric:
    """FID of images [N, H, W, 3] in [0, 1] against reference images or `FeatureStats`."""
    if weights_path is None:
        return FeatureMetric("FID", None, f"{NO_WEIGHTS} (an Inception-v3 safetensors file)")
    apply, state = pure_apply(load(weights_path, cfg))
    return frechet_metric("FID", lambda x: apply(state, x), images, reference, batch_size)
