"""Noise schedules of discrete-time diffusion and the conversions between what a denoiser predicts.

A `Schedule` is a pytree holding the per-step betas and cumulative alphas (alpha-bar) of a
variance-preserving forward process, `x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`. The builders
give the values of diffusers' `beta_schedule` options ("linear", "scaled_linear",
"squaredcos_cap_v2"); the cosine one is also Point-E's (and improved DDPM's) schedule.

Timesteps `t` are int arrays of shape [B] in [0, num_train_steps); every helper broadcasts the
per-sample coefficient over the trailing axes of `x: [B, ...]`.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

PREDICTION_TYPES = ("epsilon", "v_prediction")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Schedule:
    """Per-step coefficients of the forward process; float32, indexed by the timestep."""

    betas: jax.Array  # [T] variance added at step t
    alphas_cumprod: jax.Array  # [T] abar_t = prod_{s<=t} (1 - beta_s), decreasing
    num_train_steps: int = dataclasses.field(metadata=dict(static=True))  # T

    def _coef(self, values: jax.Array, t: ArrayLike, x: jax.Array) -> jax.Array:
        """values[t] for t: [B], shaped [B, 1, ...] to broadcast against x: [B, ...]."""
        t = jnp.asarray(t)
        if t.ndim != 1 or x.ndim < 1 or t.shape[0] != x.shape[0]:
            raise ValueError(
                f"t must have shape [B] matching x: [B, ...], got t {t.shape}, x {x.shape}"
            )
        return values[t].reshape(t.shape + (1,) * (x.ndim - 1))

    def _alphas(self, t: ArrayLike, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(sqrt(abar_t), sqrt(1 - abar_t)) broadcast against x."""
        abar = self._coef(self.alphas_cumprod, t, x)
        return jnp.sqrt(abar), jnp.sqrt(1.0 - abar)

    def add_noise(self, x0: ArrayLike, noise: ArrayLike, t: ArrayLike) -> jax.Array:
        """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0, noise: [B, ...], t: [B]."""
        x0, noise = _f32(x0, noise)
        a, s = self._alphas(t, x0)
        return a * x0 + s * noise

    def v_target(self, x0: ArrayLike, noise: ArrayLike, t: ArrayLike) -> jax.Array:
        """The velocity v = sqrt(abar_t) noise - sqrt(1 - abar_t) x0 (Salimans & Ho, 2022)."""
        x0, noise = _f32(x0, noise)
        a, s = self._alphas(t, x0)
        return a * noise - s * x0

    def predict_x0_from_eps(self, x_t: ArrayLike, eps: ArrayLike, t: ArrayLike) -> jax.Array:
        """x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)."""
        x_t, eps = _f32(x_t, eps)
        a, s = self._alphas(t, x_t)
        return (x_t - s * eps) / a

    def predict_eps_from_x0(self, x_t: ArrayLike, x0: ArrayLike, t: ArrayLike) -> jax.Array:
        """eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
        x_t, x0 = _f32(x_t, x0)
        a, s = self._alphas(t, x_t)
        return (x_t - a * x0) / s

    def predict_x0_from_v(self, x_t: ArrayLike, v: ArrayLike, t: ArrayLike) -> jax.Array:
        """x0 = sqrt(abar_t) x_t - sqrt(1 - abar_t) v."""
        x_t, v = _f32(x_t, v)
        a, s = self._alphas(t, x_t)
        return a * x_t - s * v

    def predict_eps_from_v(self, x_t: ArrayLike, v: ArrayLike, t: ArrayLike) -> jax.Array:
        """eps = sqrt(abar_t) v + sqrt(1 - abar_t) x_t."""
        x_t, v = _f32(x_t, v)
        a, s = self._alphas(t, x_t)
        return a * v + s * x_t

    def split_prediction(
        self, x_t: ArrayLike, prediction: ArrayLike, t: ArrayLike, prediction_type: str
    ) -> tuple[jax.Array, jax.Array]:
        """A denoiser's raw output -> (x0, eps), for prediction_type "epsilon" or "v_prediction"."""
        check_prediction_type(prediction_type)
        if prediction_type == "epsilon":
            return self.predict_x0_from_eps(x_t, prediction, t), jnp.asarray(
                prediction, jnp.float32
            )
        return self.predict_x0_from_v(x_t, prediction, t), self.predict_eps_from_v(
            x_t, prediction, t
        )

    def snr(self, t: ArrayLike) -> jax.Array:
        """Signal-to-noise ratio abar_t / (1 - abar_t) at t: [B] -> [B]."""
        abar = self.alphas_cumprod[jnp.asarray(t)]
        return abar / (1.0 - abar)


def check_prediction_type(prediction_type: str) -> None:
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(
            f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}"
        )


def _f32(*arrays: ArrayLike) -> list[jax.Array]:
    return [jnp.asarray(a, jnp.float32) for a in arrays]


def from_betas(betas: np.ndarray) -> Schedule:
    """A Schedule from betas [T] in (0, 1); alpha-bar is accumulated in float64."""
    betas = np.asarray(betas, np.float64)
    if betas.ndim != 1 or betas.size < 1:
        raise ValueError(f"betas must have shape [T] with T >= 1, got {betas.shape}")
    if not np.all((betas > 0) & (betas < 1)):
        raise ValueError(f"betas must lie in (0, 1), got min {betas.min()} max {betas.max()}")
    alphas_cumprod = np.cumprod(1.0 - betas)
    return Schedule(
        betas=jnp.asarray(betas, jnp.float32),
        alphas_cumprod=jnp.asarray(alphas_cumprod, jnp.float32),
        num_train_steps=int(betas.size),
    )


def _check_steps(num_train_steps: int) -> None:
    if num_train_steps < 1:
        raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")


def linear(
    num_train_steps: int = 1000, beta_start: float = 1e-4, beta_end: float = 0.02
) -> Schedule:
    """DDPM's linear betas (diffusers "linear")."""
    _check_steps(num_train_steps)
    return from_betas(np.linspace(beta_start, beta_end, num_train_steps))


def scaled_linear(
    num_train_steps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012
) -> Schedule:
    """Stable Diffusion's betas, linear in sqrt(beta) (diffusers "scaled_linear")."""
    _check_steps(num_train_steps)
    return from_betas(np.linspace(beta_start**0.5, beta_end**0.5, num_train_steps) ** 2)


def cosine_alpha_bar(s: ArrayLike) -> np.ndarray:
    """The continuous cosine alpha-bar, cos(((s + 0.008) / 1.008) * pi / 2) ** 2, s in [0, 1]."""
    return np.cos((np.asarray(s, np.float64) + 0.008) / 1.008 * math.pi / 2) ** 2


def cosine(num_train_steps: int = 1024, max_beta: float = 0.999) -> Schedule:
    """Nichol & Dhariwal's cosine schedule (diffusers "squaredcos_cap_v2", Point-E "cosine"):
    beta_i = min(1 - abar((i + 1) / T) / abar(i / T), max_beta)."""
    _check_steps(num_train_steps)
    steps = np.arange(num_train_steps, dtype=np.float64)
    ratio = cosine_alpha_bar((steps + 1) / num_train_steps) / cosine_alpha_bar(
        steps / num_train_steps
    )
    return from_betas(np.minimum(1.0 - ratio, max_beta))


BUILDERS = {"linear": linear, "scaled_linear": scaled_linear, "cosine": cosine}


def make(name: str, num_train_steps: int) -> Schedule:
    """The schedule called `name` ("linear", "scaled_linear" or "cosine") with its default betas."""
    if name not in BUILDERS:
        raise ValueError(f"schedule must be one of {tuple(BUILDERS)}, got {name!r}")
    return BUILDERS[name](num_train_steps)
