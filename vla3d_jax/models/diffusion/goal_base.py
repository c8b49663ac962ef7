"""What the two goal models share: the diffusion settings (`GoalDiffusion`), the loss, the glue
to the samplers (reading any prediction type as noise), and fake loader-shaped batches.

The loss is the MSE of whatever the network predicts, optionally min-SNR-gamma weighted (Hang et
al. 2023: weight min(SNR, gamma) in x0 space, expressed for each prediction type), masked per
sample or per point so padding never dilutes it, always in float32.
"""

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vla3d_jax import geometry
from vla3d_jax.models.diffusion import samplers, schedules

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
Batch = dict[str, Any]


def check_dtype(owner: str, name: str) -> None:
    try:
        ok = jnp.issubdtype(jnp.dtype(name), jnp.floating)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"{owner}.dtype={name!r} is not a floating dtype name")


@dataclasses.dataclass(frozen=True)
class GoalDiffusion:
    """What is diffused, how the network's output is read, and the training loss."""

    schedule: str = "cosine"  # schedules.BUILDERS: "cosine", "linear", "scaled_linear"
    num_train_steps: int = 1000
    residual: bool = True  # diffuse goal - initial (True) or the goal itself
    # "sample": the network predicts x0 (the change); "epsilon" / "v_prediction" as diffusers.
    prediction_type: str = "sample"
    # Min-SNR-gamma loss weighting (Hang et al. 2023): x0-space weight min(SNR, gamma). None: the
    # plain MSE of whatever the network predicts.
    snr_gamma: float | None = None
    sample_steps: int = 50  # default DDIM steps of `sample`
    cond_dropout: float = 0.05  # conditioning dropout (per InstructPix2Pix case for RGB-D)

    def __post_init__(self):
        if self.schedule not in schedules.BUILDERS:
            raise ValueError(
                f"GoalDiffusion.schedule must be one of {tuple(schedules.BUILDERS)}, "
                f"got {self.schedule!r}"
            )
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(
                f"GoalDiffusion.prediction_type must be one of {PREDICTION_TYPES}, "
                f"got {self.prediction_type!r}"
            )
        if not 1 <= self.sample_steps <= self.num_train_steps:
            raise ValueError(
                f"GoalDiffusion.sample_steps={self.sample_steps} must be in [1, "
                f"num_train_steps={self.num_train_steps}]"
            )
        if self.snr_gamma is not None and not self.snr_gamma > 0:
            raise ValueError(f"GoalDiffusion.snr_gamma must be > 0 or None, got {self.snr_gamma}")
        if not 0.0 <= self.cond_dropout <= 1.0 / 3.0:
            raise ValueError(
                f"GoalDiffusion.cond_dropout must be in [0, 1/3], got {self.cond_dropout}"
            )

    def make_schedule(self) -> schedules.Schedule:
        return schedules.make(self.schedule, self.num_train_steps)


def as_epsilon(spec: GoalDiffusion, schedule, x_t, prediction, t) -> jax.Array:
    """The network's raw output read as noise (what the samplers take)."""
    if spec.prediction_type == "sample":
        return schedule.predict_eps_from_x0(x_t, prediction, t)
    if spec.prediction_type == "v_prediction":
        return schedule.predict_eps_from_v(x_t, prediction, t)
    return jnp.asarray(prediction, jnp.float32)


def as_x0(spec: GoalDiffusion, schedule, x_t, prediction, t) -> jax.Array:
    if spec.prediction_type == "sample":
        return jnp.asarray(prediction, jnp.float32)
    return schedule.split_prediction(x_t, prediction, t, spec.prediction_type)[0]


def _expand(x: jax.Array, like: jax.Array) -> jax.Array:
    return x.reshape(x.shape + (1,) * (like.ndim - x.ndim))


def diffusion_loss(
    spec: GoalDiffusion, schedule, prediction, x0, noise, x_t, t, mask
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Masked (optionally min-SNR weighted) MSE against the prediction type's target, float32.

    mask: a leading part of x0's shape ([B] samples, [B, N] points); the mean runs over the
    selected elements, so padding never dilutes it. Metrics: "x0_mse", "target_rms"."""
    prediction, x0 = jnp.asarray(prediction, jnp.float32), jnp.asarray(x0, jnp.float32)
    if spec.prediction_type == "sample":
        target = x0
    elif spec.prediction_type == "v_prediction":
        target = schedule.v_target(x0, noise, t)
    else:
        target = jnp.asarray(noise, jnp.float32)
    weight = jnp.broadcast_to(_expand(jnp.asarray(mask, jnp.float32), x0), x0.shape)
    count = jnp.maximum(jnp.sum(weight), 1.0)
    per_sample = jnp.ones(t.shape, jnp.float32)
    if spec.snr_gamma is not None:
        snr = schedule.snr(t)
        plain = {"epsilon": snr, "v_prediction": snr + 1.0, "sample": jnp.ones_like(snr)}
        per_sample = jnp.minimum(snr, spec.snr_gamma) / plain[spec.prediction_type]
    sq = jnp.square(prediction - target) * weight
    loss = jnp.sum(sq * _expand(per_sample, sq)) / count
    x0_err = jnp.square(as_x0(spec, schedule, x_t, prediction, t) - x0) * weight
    metrics = {
        "x0_mse": jnp.sum(x0_err) / count,
        "target_rms": jnp.sqrt(jnp.sum(jnp.square(target) * weight) / count),
    }
    return loss, metrics


def noise_step(spec: GoalDiffusion, x0: jax.Array, rng: jax.Array):
    schedule = spec.make_schedule()
    rng_t, rng_n = jax.random.split(rng)
    t = jax.random.randint(rng_t, (x0.shape[0],), 0, spec.num_train_steps)
    noise = jax.random.normal(rng_n, x0.shape)
    return schedule, t, noise, schedule.add_noise(x0, noise, t)


def run_sampler(spec, model_fn, shape, rng, steps) -> jax.Array:
    schedule = spec.make_schedule()
    rng_x, rng_steps = jax.random.split(rng)
    x_T = jax.random.normal(rng_x, shape)
    cfg = samplers.SamplerConfig(num_steps=steps)
    return samplers.sample(cfg, model_fn, schedule, x_T, rng_steps, "epsilon")


def is_one(x: Any) -> bool:
    return isinstance(x, int | float) and float(x) == 1.0


def sample_mask_of(batch: Batch, sample_mask) -> jax.Array:
    return jnp.asarray(batch["has_goal"] if sample_mask is None else sample_mask, bool)


def fake_prompts(rng: jax.Array, text: Any, batch_size: int) -> dict[str, np.ndarray]:
    k_ids, k_len = jax.random.split(rng)
    ids = np.asarray(jax.random.randint(k_ids, (batch_size, text.max_len), 3, text.vocab_size))
    lengths = np.asarray(jax.random.randint(k_len, (batch_size,), 4, text.max_len + 1))
    mask = np.arange(text.max_len)[None] < lengths[:, None]
    return {"prompt_ids": np.where(mask, ids, 0).astype(np.int32), "prompt_mask": mask}


def fake_frames(rng: jax.Array, batch_size: int, height: int, width: int) -> dict[str, np.ndarray]:
    """A loader-shaped batch (one scene, one view) of a camera looking down at the workspace: the
    start and goal show planes at random heights above the table (so clouds keep points), with
    random colours. Shapes: rgb [B, 1, 1, H, W, 3], goal_rgb [B, 1, H, W, 3], and so on."""
    k_rgb, k_goal, k_h = jax.random.split(rng, 3)
    K = geometry.intrinsics_from_fovy(45.0, height, width)
    c2w = geometry.look_at(jnp.array([0.9, 0.0, 0.8]), jnp.array([0.0, 0.0, 0.05]))
    origin, dirs = geometry.camera_rays(K, c2w, height, width, normalize=False)
    heights = jax.random.uniform(k_h, (2, batch_size, 1, 1), minval=0.03, maxval=0.3)
    ripple = 0.05 * jnp.sin(jnp.arange(width) / 3.0)[None, None, None, :]
    depth = (heights + ripple - origin[2]) / jnp.minimum(dirs[..., 2], -1e-3)  # z-depth
    depth = np.asarray(jnp.where(depth > 0, depth, jnp.inf), np.float32)
    rgb = [
        np.asarray(jax.random.randint(k, (batch_size, height, width, 3), 0, 256), np.uint8)
        for k in (k_rgb, k_goal)
    ]
    return {
        "rgb": rgb[0][:, None, None],
        "depth": depth[0][:, None, None],
        "K": np.broadcast_to(np.asarray(K, np.float32), (batch_size, 1, 1, 3, 3)).copy(),
        "cam2world": np.broadcast_to(np.asarray(c2w, np.float32), (batch_size, 1, 1, 4, 4)).copy(),
        "goal_rgb": rgb[1][:, None],
        "goal_depth": depth[1][:, None],
        "has_goal": np.ones(batch_size, bool),
    }
