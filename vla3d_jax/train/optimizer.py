"""The optimiser shared by every training stage: AdamW on a warm-up + cosine schedule, with
gradient clipping, gradient accumulation and frozen parameters.

Frozen parameters go through `optax.set_to_zero` under `optax.multi_transform`, so the AdamW
branch never sees them: they carry no moments (their slots in the optimiser state are empty
`optax.MaskedNode`s) and their gradients are never used, so XLA does not compute them. The
train step also passes them through untouched, so they stay bit-identical.

Weight decay applies to weight matrices and embeddings only: leaves named `bias` or `scale`
(Flax's names for biases and normalisation scales) and leaves of fewer than two dimensions are
not decayed, as is usual for AdamW on transformers.

Accumulation (`optax.MultiSteps`) sits inside the trainable branch, so the accumulated gradients
also cover only the trainable parameters. The schedule counts optimiser *updates*: with
`accumulate_steps=k`, one update happens every k train steps (micro-batches).
"""

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

TRAINABLE, FROZEN = "trainable", "frozen"
_NO_DECAY_NAMES = ("bias", "scale")

# A mask is a pytree of Python bools with the structure of the parameters (True = trained), or
# a function from the parameters to one (the optax convention for masks).
Mask = Any | Callable[[Any], Any]


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    peak_lr: float = 1e-5  # learning rate reached at the end of warm-up (paper: 1e-5)
    init_lr: float = 1e-8  # learning rate of the first update (paper: 1e-8)
    warmup_steps: int = 1000  # updates of linear warm-up from init_lr to peak_lr (paper: 1k)
    end_lr: float = 1e-6  # learning rate at total_steps, reached by cosine decay (paper: 1e-6)
    total_steps: int = 100_000  # optimiser updates the schedule spans; constant end_lr after
    b1: float = 0.9  # AdamW first-moment decay (paper: 0.9)
    b2: float = 0.999  # AdamW second-moment decay (paper: 0.999)
    eps: float = 1e-8  # AdamW denominator floor
    weight_decay: float = 0.05  # decoupled weight decay on matrices and embeddings (paper: 0.05)
    grad_clip_norm: float | None = None  # clip the global gradient norm to this; None = off (paper)
    accumulate_steps: int = 1  # micro-batches averaged into each update (1 = no accumulation)

    def __post_init__(self):
        for field in ("peak_lr", "init_lr", "end_lr", "weight_decay", "eps"):
            value = getattr(self, field)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"OptimizerConfig.{field} must be finite and >= 0, got {value}")
        if self.peak_lr <= 0:
            raise ValueError(f"OptimizerConfig.peak_lr must be > 0, got {self.peak_lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"OptimizerConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.total_steps <= self.warmup_steps:
            raise ValueError(
                f"OptimizerConfig.total_steps={self.total_steps} must be greater than "
                f"warmup_steps={self.warmup_steps}"
            )
        for field in ("b1", "b2"):
            if not 0 <= getattr(self, field) < 1:
                raise ValueError(
                    f"OptimizerConfig.{field} must be in [0, 1), got {getattr(self, field)}"
                )
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0:
            raise ValueError(
                f"OptimizerConfig.grad_clip_norm must be > 0 or None, got {self.grad_clip_norm}"
            )
        if self.accumulate_steps < 1:
            raise ValueError(
                f"OptimizerConfig.accumulate_steps must be >= 1, got {self.accumulate_steps}"
            )


def make_schedule(cfg: OptimizerConfig) -> optax.Schedule:
    """Learning rate per update count: exactly `init_lr` at 0, `peak_lr` at `warmup_steps`
    (linear in between), cosine down to exactly `end_lr` at `total_steps`, then constant.

    Written out rather than taken from `optax.warmup_cosine_decay_schedule`, whose warm-up
    computes `(init - peak) + peak` in float32 and so starts at 9.3e-9 for init 1e-8, peak 1e-2.
    """
    warmup, decay = cfg.warmup_steps, cfg.total_steps - cfg.warmup_steps

    def schedule(count: jax.Array) -> jax.Array:
        count = jnp.asarray(count, jnp.float32)
        ramp = cfg.init_lr + (cfg.peak_lr - cfg.init_lr) * (count / max(warmup, 1))
        t = jnp.clip((count - warmup) / decay, 0.0, 1.0)
        cosine = cfg.end_lr + (cfg.peak_lr - cfg.end_lr) * 0.5 * (1.0 + jnp.cos(jnp.pi * t))
        return jnp.where(count < warmup, ramp, jnp.where(t >= 1.0, cfg.end_lr, cosine))

    return schedule


def _path_name(key: Any) -> Any:
    for attr in ("key", "name", "idx"):
        if hasattr(key, attr):
            return getattr(key, attr)
    return key


def decay_mask(params: Any) -> Any:
    """True for the leaves AdamW decays: at least 2-D and not named `bias` / `scale`."""

    def decays(path, leaf):
        names = [_path_name(k) for k in path]
        names = [n for n in names if n != "value"]  # nnx.Variable wraps its array as `.value`
        return leaf.ndim >= 2 and not (names and names[-1] in _NO_DECAY_NAMES)

    return jax.tree_util.tree_map_with_path(decays, params)


def resolve_mask(trainable: Mask | None, params: Any) -> Any:
    """`trainable` as a bool pytree with the structure of `params`, checked against it."""
    mask = trainable(params) if callable(trainable) else trainable
    if mask is None:
        return jax.tree.map(lambda _: True, params)
    want = jax.tree.structure(params)
    got = jax.tree.structure(mask)
    if got != want:
        raise ValueError(
            "trainable mask must have the structure of the parameters (one bool per leaf); "
            f"got {got}, expected {want}"
        )
    leaves = jax.tree.leaves(mask)
    bad = [m for m in leaves if not isinstance(m, bool)]
    if bad:
        raise TypeError(f"trainable mask leaves must be Python bools, got {type(bad[0]).__name__}")
    if not any(leaves):
        raise ValueError("trainable mask freezes every parameter: nothing would train")
    return mask


@dataclasses.dataclass(frozen=True)
class Optimizer:
    """An optax transformation plus what the train step needs to know about it."""

    cfg: OptimizerConfig
    tx: optax.GradientTransformation  # init(params) / update(grads, state, params)
    schedule: optax.Schedule  # learning rate per optimiser update
    trainable: Mask | None  # None: every parameter trains

    def init(self, params: Any) -> optax.OptState:
        self.trainable_mask(params)  # validates the mask before optax sees it
        return self.tx.init(params)

    def trainable_mask(self, params: Any) -> Any:
        """The bool pytree (structure of `params`) of trained leaves."""
        return resolve_mask(self.trainable, params)

    def update_count(self, opt_state: optax.OptState) -> jax.Array:
        """Optimiser updates applied so far (int32 scalar): the schedule's step."""

        def is_count(x):
            return isinstance(x, optax.ScaleByScheduleState)

        counts = [s.count for s in jax.tree.leaves(opt_state, is_leaf=is_count) if is_count(s)]
        if len(counts) != 1:
            raise ValueError(f"expected one schedule count in the optimiser state, found {counts}")
        return counts[0]

    def learning_rate(self, opt_state: optax.OptState) -> jax.Array:
        """The learning rate of the next update (float32 scalar)."""
        return jnp.asarray(self.schedule(self.update_count(opt_state)), jnp.float32)


def make_optimizer(cfg: OptimizerConfig, trainable: Mask | None = None) -> Optimizer:
    """AdamW (decoupled decay, see `decay_mask`) on `make_schedule(cfg)`, after global-norm
    clipping of the (accumulated) trainable gradients, accumulated over `cfg.accumulate_steps`
    micro-batches; leaves where `trainable` is False are frozen (no update, no moments)."""
    schedule = make_schedule(cfg)
    adamw = optax.adamw(
        schedule, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay, mask=decay_mask
    )
    chain = (
        [adamw]
        if cfg.grad_clip_norm is None
        else [
            optax.clip_by_global_norm(cfg.grad_clip_norm),
            adamw,
        ]
    )
    inner = optax.chain(*chain)
    if cfg.accumulate_steps > 1:
        inner = optax.MultiSteps(inner, every_k_schedule=cfg.accumulate_steps)
        inner = inner.gradient_transformation()

    def labels(params):
        return jax.tree.map(lambda m: TRAINABLE if m else FROZEN, resolve_mask(trainable, params))

    tx = optax.multi_transform({TRAINABLE: inner, FROZEN: optax.set_to_zero()}, labels)
    return Optimizer(cfg=cfg, tx=tx, schedule=schedule, trainable=trainable)
