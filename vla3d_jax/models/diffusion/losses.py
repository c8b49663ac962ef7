"""Denoising losses: the MSE between a denoiser's output and its epsilon or velocity target.

Always computed in float32 whatever the model's compute dtype. A mask selects the entries that
count: per element (`mask` of the same shape as `x0`) or per point / pixel / token (`mask` of the
leading axes of `x0`, e.g. [B, N] for points [B, N, C]); the loss is the mean over the selected
elements, so padding never dilutes it.
"""

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

from vla3d_jax.models.diffusion.schedules import Schedule, check_prediction_type


def prediction_target(
    schedule: Schedule, x0: ArrayLike, noise: ArrayLike, t: ArrayLike, prediction_type: str
) -> jax.Array:
    """What the denoiser should output at x_t = add_noise(x0, noise, t): noise or velocity."""
    check_prediction_type(prediction_type)
    if prediction_type == "epsilon":
        return jnp.asarray(noise, jnp.float32)
    return schedule.v_target(x0, noise, t)


def _expand_mask(mask: ArrayLike, shape: tuple[int, ...]) -> jax.Array:
    """A mask over the leading axes of `shape` (or all of them) -> float32 of `shape`."""
    mask = jnp.asarray(mask)
    if mask.ndim > len(shape) or tuple(shape[: mask.ndim]) != mask.shape:
        raise ValueError(
            f"mask must have shape {shape} or a leading part of it (e.g. {shape[:-1]}), "
            f"got {mask.shape}"
        )
    mask = mask.reshape(mask.shape + (1,) * (len(shape) - mask.ndim))
    return jnp.broadcast_to(mask, shape).astype(jnp.float32)


def masked_mse(
    prediction: ArrayLike, target: ArrayLike, mask: ArrayLike | None = None
) -> jax.Array:
    """Mean squared error over the entries where mask is true; float32 scalar.

    An all-false mask gives 0 (not NaN), so a batch of padding contributes nothing.
    """
    prediction = jnp.asarray(prediction, jnp.float32)
    target = jnp.asarray(target, jnp.float32)
    if prediction.shape != target.shape:
        raise ValueError(f"prediction {prediction.shape} and target {target.shape} must match")
    sq = jnp.square(prediction - target)
    if mask is None:
        return jnp.mean(sq)
    weight = _expand_mask(mask, sq.shape)
    return jnp.sum(sq * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def denoising_loss(
    schedule: Schedule,
    prediction: ArrayLike,
    x0: ArrayLike,
    noise: ArrayLike,
    t: ArrayLike,
    prediction_type: str = "epsilon",
    mask: ArrayLike | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The diffusion training loss for a denoiser output at x_t = add_noise(x0, noise, t).

    prediction, x0, noise: [B, ...]; t: [B] int; mask: None, [B, ...] or a leading part of it.
    Returns (loss, metrics): the float32 scalar MSE against the `prediction_type` target, and
    scalar metrics "loss", "prediction_rms", "target_rms" and "mask_fraction".
    """
    prediction = jnp.asarray(prediction, jnp.float32)
    goal = prediction_target(schedule, x0, noise, t, prediction_type)
    if prediction.shape != goal.shape:
        raise ValueError(f"prediction {prediction.shape} must have the shape of x0 {goal.shape}")
    loss = masked_mse(prediction, goal, mask)
    weight = jnp.ones(goal.shape, jnp.float32) if mask is None else _expand_mask(mask, goal.shape)
    count = jnp.maximum(jnp.sum(weight), 1.0)
    metrics = {
        "loss": loss,
        "prediction_rms": jnp.sqrt(jnp.sum(jnp.square(prediction) * weight) / count),
        "target_rms": jnp.sqrt(jnp.sum(jnp.square(goal) * weight) / count),
        "mask_fraction": jnp.mean(weight),
    }
    return loss, metrics
