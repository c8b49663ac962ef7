"""Goal-image metrics: PSNR and SSIM of RGB goals (through dm_pix) and depth RMSE over valid pixels.

SSIM uses the standard Gaussian window (11 x 11, sigma 1.5, k1 0.01, k2 0.03), averaged over
channels. PSNR of two identical images is +inf. FID and CLIP similarity, which need feature
networks, are in `vla3d_jax.eval.features`.
"""

import functools

import dm_pix
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

SSIM_FILTER_SIZE, SSIM_SIGMA = 11, 1.5


def _unit_images(name: str, x: ArrayLike, max_value: float) -> jax.Array:
    """[B, H, W, C] images in [0, max_value] -> float32 in [0, 1]."""
    x = jnp.asarray(x)
    if x.ndim != 4:
        raise ValueError(f"{name} must be [B, H, W, C] images, got shape {x.shape}")
    if not max_value > 0:
        raise ValueError(f"max_value must be > 0, got {max_value}")
    if x.dtype == jnp.uint8 and max_value == 1.0:
        raise ValueError(f"{name} is uint8: pass max_value=255.0 (max_value is the value of white)")
    return x.astype(jnp.float32) / max_value


def _pair(pred: ArrayLike, target: ArrayLike, max_value: float) -> tuple[jax.Array, jax.Array]:
    pred, target = _unit_images("pred", pred, max_value), _unit_images("target", target, max_value)
    if pred.shape != target.shape:
        raise ValueError(f"pred and target must have one shape, got {pred.shape}, {target.shape}")
    return pred, target


@functools.partial(jax.jit, static_argnames="max_value")
def psnr(pred: ArrayLike, target: ArrayLike, max_value: float = 1.0) -> jax.Array:
    """PSNR in dB per image: pred, target [B, H, W, C] in [0, max_value] -> [B]."""
    return dm_pix.psnr(*_pair(pred, target, max_value))


@functools.partial(jax.jit, static_argnames="max_value")
def ssim(pred: ArrayLike, target: ArrayLike, max_value: float = 1.0) -> jax.Array:
    """SSIM per image (Gaussian window): pred, target [B, H, W, C] in [0, max_value] -> [B]."""
    pred, target = _pair(pred, target, max_value)
    if min(pred.shape[1:3]) < SSIM_FILTER_SIZE:
        raise ValueError(f"SSIM needs images of at least 11 x 11 pixels, got {pred.shape[1:3]}")
    return dm_pix.ssim(pred, target, max_val=1.0, filter_size=SSIM_FILTER_SIZE)


@jax.jit
def depth_errors(
    pred: ArrayLike, target: ArrayLike, valid: ArrayLike | None = None
) -> dict[str, jax.Array]:
    """Depth RMSE over valid pixels. pred, target: [B, H, W] metres; valid: optional [B, H, W].

    A target pixel with no return (non-finite or <= 0) or outside `valid` is excluded and counted
    in `no_return` [B]; a predicted pixel that is non-finite where the target is valid is
    excluded and counted in `bad_prediction` [B]. Returns per image `rmse` [B] (NaN for an image
    with no valid pixel) and `valid_pixels` [B]; over the batch `mean_rmse` (mean over images with
    a valid pixel), `pooled_rmse` (over all valid pixels) and `images_without_valid_pixels`.
    """
    pred, target = jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32)
    if pred.ndim != 3 or pred.shape != target.shape:
        raise ValueError(
            f"pred and target must both be [B, H, W], got {pred.shape}, {target.shape}"
        )
    returned = jnp.isfinite(target) & (target > 0)
    if valid is not None:
        valid = jnp.asarray(valid)
        if valid.shape != target.shape or valid.dtype != jnp.bool_:
            raise ValueError(f"valid must be bool {target.shape}, got {valid.dtype} {valid.shape}")
        returned = returned & valid
    good = returned & jnp.isfinite(pred)
    count = functools.partial(jnp.sum, axis=(1, 2), dtype=jnp.int32)
    sq_sum = jnp.sum(jnp.where(good, pred - target, 0.0) ** 2, axis=(1, 2))
    n = count(good)
    rmse = jnp.where(n > 0, jnp.sqrt(sq_sum / jnp.maximum(n, 1)), jnp.nan)
    has = n > 0
    return {
        "rmse": rmse,
        "valid_pixels": n,
        "no_return": count(~returned),
        "bad_prediction": count(returned & ~jnp.isfinite(pred)),
        "mean_rmse": jnp.sum(jnp.where(has, rmse, 0.0)) / jnp.sum(has),  # NaN if none has any
        "pooled_rmse": jnp.sqrt(jnp.sum(sq_sum) / jnp.sum(n)),
        "images_without_valid_pixels": jnp.sum(~has, dtype=jnp.int32),
    }
