"""Samplers (DDPM, DDIM) and classifier-free guidance over any denoiser, each a `lax.scan`.

A *denoiser* is `denoise(x_t, t, cond) -> prediction`: x_t [B, ...] float, t [B] int32 training
timesteps, `cond` any pytree whose leaves have the batch as their leading axis, and the raw
prediction (noise for "epsilon", velocity for "v_prediction") of the shape of x_t. The guidance
helpers turn a denoiser and its conditioning into a *model function* `model_fn(x_t, t)`; the
samplers run a model function from pure noise x_T to x0.

Inference timesteps follow diffusers' "leading" spacing by default (DDIM's and DDPM's default):
with T training steps and S inference steps, step_ratio = T // S and the timesteps are
`(S-1, ..., 1, 0) * step_ratio + steps_offset`; each step goes from t to t - step_ratio, and the
last lands on alpha-bar 1 (DDIM's `set_alpha_to_one`). "trailing" spacing (`round(T - k T / S) - 1`
for k = 0..S-1) starts at the noisiest step T - 1 instead. The number of steps is static (it sets
the scan length); guidance scales and the batch are ordinary traced values.
"""

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import ArrayLike

from vla3d_jax.models.diffusion.schedules import Schedule, check_prediction_type

ModelFn = Callable[[jax.Array, jax.Array], jax.Array]  # (x_t [B, ...], t [B]) -> prediction
Denoiser = Callable[[jax.Array, jax.Array, Any], jax.Array]  # (x_t, t, cond) -> prediction
SPACINGS = ("leading", "trailing")
KINDS = ("ddim", "ddpm")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    kind: str = "ddim"  # "ddim" or "ddpm" (ancestral, fixed small variance)
    num_steps: int = 50  # inference steps, at most the schedule's training steps
    eta: float = 0.0  # DDIM noise: 0 is deterministic, 1 adds DDPM's posterior variance
    spacing: str = "leading"  # inference timestep spacing, see the module docstring
    steps_offset: int = 0  # added to every inference timestep (Stable Diffusion uses 1)
    clip_x0: float | None = None  # clamp predicted x0 into [-c, c] each step (None: no clamp)
    final_alpha_one: bool = True  # DDIM: the step past t=0 lands on alpha-bar 1 (else abar_0)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"SamplerConfig.kind must be one of {KINDS}, got {self.kind!r}")
        if self.spacing not in SPACINGS:
            raise ValueError(
                f"SamplerConfig.spacing must be one of {SPACINGS}, got {self.spacing!r}"
            )
        if self.num_steps < 1:
            raise ValueError(f"SamplerConfig.num_steps must be >= 1, got {self.num_steps}")
        if self.eta < 0:
            raise ValueError(f"SamplerConfig.eta must be >= 0, got {self.eta}")
        if self.steps_offset < 0:
            raise ValueError(f"SamplerConfig.steps_offset must be >= 0, got {self.steps_offset}")
        if self.clip_x0 is not None and self.clip_x0 <= 0:
            raise ValueError(f"SamplerConfig.clip_x0 must be None or > 0, got {self.clip_x0}")


def timesteps(
    num_train_steps: int, num_steps: int, spacing: str = "leading", steps_offset: int = 0
) -> np.ndarray:
    """The inference timesteps [num_steps], descending (diffusers' `set_timesteps`)."""
    if not 1 <= num_steps <= num_train_steps:
        raise ValueError(f"num_steps must be in [1, {num_train_steps}], got {num_steps}")
    if spacing == "leading":
        ts = np.arange(num_steps)[::-1] * (num_train_steps // num_steps) + steps_offset
    elif spacing == "trailing":
        ts = np.round(np.arange(num_train_steps, 0, -num_train_steps / num_steps)) - 1
        ts = ts[:num_steps] + steps_offset
    else:
        raise ValueError(f"spacing must be one of {SPACINGS}, got {spacing!r}")
    if ts.max() >= num_train_steps:
        raise ValueError(
            f"steps_offset={steps_offset} puts timestep {int(ts.max())} past the schedule's "
            f"{num_train_steps} training steps"
        )
    return ts.astype(np.int32)


# ------------------------------------------------------------------------------------ guidance


def _concat_batches(*conds: Any) -> Any:
    """Concatenate conditioning pytrees of one structure along their leading (batch) axis."""
    structures = {jax.tree.structure(c) for c in conds}
    if len(structures) != 1:
        raise ValueError(f"guidance branches must share one pytree structure, got {structures}")
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *conds)


def _batched(denoise: Denoiser, conds: tuple[Any, ...]) -> Callable:
    """Run every conditioning branch in one denoiser call; returns the predictions per branch."""
    n = len(conds)
    cond = _concat_batches(*conds)

    def run(x_t: jax.Array, t: jax.Array) -> list[jax.Array]:
        out = denoise(jnp.concatenate([x_t] * n), jnp.concatenate([t] * n), cond)
        return jnp.split(out, n, axis=0)

    return run


def conditional(denoise: Denoiser, cond: Any) -> ModelFn:
    """No guidance: the denoiser under `cond`."""
    return lambda x_t, t: denoise(x_t, t, cond)


def guided(denoise: Denoiser, cond: Any, uncond: Any, scale: ArrayLike) -> ModelFn:
    """Classifier-free guidance: e_u + scale * (e_c - e_u), both branches in one batched call.

    `uncond` is the conditioning with its dropped-out form (e.g. the null embedding); it must have
    the structure and shapes of `cond`. scale 1 gives the conditional prediction.
    """
    run = _batched(denoise, (uncond, cond))

    def model_fn(x_t: jax.Array, t: jax.Array) -> jax.Array:
        e_u, e_c = run(x_t, t)
        return e_u + scale * (e_c - e_u)

    return model_fn


def guided_two_scale(
    denoise: Denoiser,
    full: Any,
    image: Any,
    none: Any,
    image_scale: ArrayLike,
    text_scale: ArrayLike,
) -> ModelFn:
    """InstructPix2Pix guidance over three branches batched in one call:
    e_none + image_scale * (e_image - e_none) + text_scale * (e_full - e_image).

    full: image and text conditioning; image: image only (text dropped); none: both dropped.
    Both scales 1 give the fully conditioned prediction.
    """
    run = _batched(denoise, (none, image, full))

    def model_fn(x_t: jax.Array, t: jax.Array) -> jax.Array:
        e_none, e_image, e_full = run(x_t, t)
        return e_none + image_scale * (e_image - e_none) + text_scale * (e_full - e_image)

    return model_fn


# ------------------------------------------------------------------------------------ samplers


def _step_table(
    schedule: Schedule, cfg: SamplerConfig, final_alpha: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(t [S] int32, abar_t [S], abar_prev [S]) for each inference step, prev = t - T // S."""
    ts = timesteps(schedule.num_train_steps, cfg.num_steps, cfg.spacing, cfg.steps_offset)
    prev = ts - schedule.num_train_steps // cfg.num_steps
    abar = schedule.alphas_cumprod
    abar_prev = jnp.where(prev >= 0, abar[np.maximum(prev, 0)], final_alpha)
    return jnp.asarray(ts), abar[ts], abar_prev


def _x0_eps(
    model_fn: ModelFn, schedule: Schedule, x: jax.Array, t: jax.Array, cfg: SamplerConfig, kind: str
) -> tuple[jax.Array, jax.Array]:
    """Predicted (x0, eps) at x_t, with x0 optionally clamped and eps made consistent with it."""
    prediction = jnp.asarray(model_fn(x, t), jnp.float32)
    if prediction.shape != x.shape:
        raise ValueError(f"the model returned {prediction.shape}, expected the sample's {x.shape}")
    x0, eps = schedule.split_prediction(x, prediction, t, kind)
    if cfg.clip_x0 is not None:
        x0 = jnp.clip(x0, -cfg.clip_x0, cfg.clip_x0)
        eps = schedule.predict_eps_from_x0(x, x0, t)
    return x0, eps


def _bcast(scalar: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.reshape(scalar, (1,) * x.ndim)


def sample(
    cfg: SamplerConfig,
    model_fn: ModelFn,
    schedule: Schedule,
    x_T: ArrayLike,
    rng: jax.Array,
    prediction_type: str = "epsilon",
) -> jax.Array:
    """Run `cfg`'s sampler from noise x_T [B, ...] to a sample x0 [B, ...] (float32).

    `rng` draws the per-step noise (unused by DDIM with eta 0, so that path is deterministic).
    """
    check_prediction_type(prediction_type)
    x_T = jnp.asarray(x_T, jnp.float32)
    if x_T.ndim < 1:
        raise ValueError(f"x_T must have shape [B, ...], got {x_T.shape}")
    if cfg.kind == "ddim":
        final_alpha = 1.0 if cfg.final_alpha_one else schedule.alphas_cumprod[0]
    else:
        final_alpha = 1.0
    ts, abar_t, abar_prev = _step_table(schedule, cfg, final_alpha)
    batch = x_T.shape[0]
    noisy = cfg.kind == "ddpm" or cfg.eta > 0

    def step(x, inputs):
        i, t, a_t, a_prev = inputs
        t_b = jnp.full((batch,), t, jnp.int32)
        x0, eps = _x0_eps(model_fn, schedule, x, t_b, cfg, prediction_type)
        noise = jax.random.normal(jax.random.fold_in(rng, i), x.shape) if noisy else None
        if cfg.kind == "ddim":
            var = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev)
            std = cfg.eta * jnp.sqrt(var)
            direction = jnp.sqrt(jnp.maximum(1.0 - a_prev - std**2, 0.0))
            x_prev = jnp.sqrt(a_prev) * x0 + _bcast(direction, x) * eps
            if noisy:
                x_prev = x_prev + _bcast(std, x) * noise
        else:
            alpha = a_t / a_prev  # the one-step alpha between t and prev
            beta = 1.0 - alpha
            coef_x0 = jnp.sqrt(a_prev) * beta / (1.0 - a_t)
            coef_xt = jnp.sqrt(alpha) * (1.0 - a_prev) / (1.0 - a_t)
            std = jnp.sqrt(jnp.maximum((1.0 - a_prev) / (1.0 - a_t) * beta, 1e-20))
            std = jnp.where(t > 0, std, 0.0)  # no noise on the final step
            x_prev = _bcast(coef_x0, x) * x0 + _bcast(coef_xt, x) * x + _bcast(std, x) * noise
        return x_prev, None

    steps = (jnp.arange(cfg.num_steps), ts, abar_t, abar_prev)
    x0, _ = lax.scan(step, x_T, steps)
    return x0


def ddim_sample(
    model_fn: ModelFn,
    schedule: Schedule,
    x_T: ArrayLike,
    rng: jax.Array,
    num_steps: int = 50,
    eta: float = 0.0,
    prediction_type: str = "epsilon",
    **options: Any,
) -> jax.Array:
    """DDIM (Song et al., 2021) from x_T [B, ...]; `options` are further SamplerConfig fields."""
    cfg = SamplerConfig(kind="ddim", num_steps=num_steps, eta=eta, **options)
    return sample(cfg, model_fn, schedule, x_T, rng, prediction_type)


def ddpm_sample(
    model_fn: ModelFn,
    schedule: Schedule,
    x_T: ArrayLike,
    rng: jax.Array,
    num_steps: int | None = None,
    prediction_type: str = "epsilon",
    **options: Any,
) -> jax.Array:
    """Ancestral DDPM (Ho et al., 2020) with the fixed small posterior variance, over `num_steps`
    spaced steps (default: every training step); `options` are further SamplerConfig fields."""
    num_steps = schedule.num_train_steps if num_steps is None else num_steps
    cfg = SamplerConfig(kind="ddpm", num_steps=num_steps, **options)
    return sample(cfg, model_fn, schedule, x_T, rng, prediction_type)
