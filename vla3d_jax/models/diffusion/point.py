"""The point-cloud goal model: a Point-E-style diffusion transformer over (x, y, z, r, g, b) points.

Each point of the noisy goal cloud is concatenated with the same-index point of the initial cloud
(12 channels) and linearly embedded into a token. A timestep token and the conditioning tokens
(e.g. instruction text states, or the projector's output in the alignment stage) are prepended;
a pre-LN transformer attends over the whole sequence; a linear head reads the noise (6 channels)
off the point tokens. There is no positional encoding over the point index, so the model is
permutation equivariant over points and samples more points (8192) than it trained on (2048).

Clouds live in the unit sphere fitted over start and goal together (`prepare_pair`), colours in
[-1, 1]. `train_loss` is the epsilon-MSE with 5% conditioning dropout to a learned null token;
`sample` runs DDIM with classifier-free guidance (64 steps, scale 2).
"""

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx
from jax import lax
from jax.typing import ArrayLike

from vla3d_jax.geometry import check_shape, denormalize_unit_sphere, normalize_unit_sphere
from vla3d_jax.models.diffusion import samplers, schedules
from vla3d_jax.models.diffusion.losses import denoising_loss
from vla3d_jax.point_sampling import gather_points


@dataclasses.dataclass(frozen=True)
class PointDiffusionConfig:
    width: int = 512  # token width of the transformer
    depth: int = 12  # pre-LN transformer blocks
    num_heads: int = 8  # attention heads; must divide width
    mlp_ratio: int = 4  # hidden width of each block's MLP, in multiples of width
    in_channels: int = 12  # per point: noisy goal xyzrgb + initial cloud xyzrgb
    out_channels: int = 6  # per point: the predicted noise on xyzrgb
    cond_dim: int = 768  # width of the conditioning tokens before their projection
    cond_len: int = 77  # conditioning tokens per sample in `inputs_spec` (any count works)
    num_points: int = 2048  # points per cloud in training (`inputs_spec`); sampling takes any
    schedule: str = "cosine"  # noise schedule, see schedules.BUILDERS
    num_train_steps: int = 1024  # diffusion training timesteps
    prediction_type: str = "epsilon"  # what the head predicts: "epsilon" or "v_prediction"
    cond_drop_prob: float = 0.05  # training rate of replacing the conditioning by the null token
    sample_steps: int = 64  # default DDIM steps of `sample`
    guidance_scale: float = 2.0  # default classifier-free guidance scale of `sample`
    clip_x0: float | None = 1.0  # samplers clamp predicted clouds into [-1, 1] (None: no clamp)
    # Queries per attention chunk (0: all at once). The logits of one chunk are [B, heads, chunk,
    # tokens]; chunks bound the memory of sampling 8192 points on devices without flash attention.
    query_chunk: int = 0
    zero_init_output: bool = True  # the head starts at zero, so the first prediction is 0
    dtype: str = "float32"  # compute dtype ("bfloat16" on accelerators); params stay float32

    def __post_init__(self):
        def need(ok: bool, field: str, what: str) -> None:
            if not ok:
                value = getattr(self, field)
                raise ValueError(f"PointDiffusionConfig.{field}={value!r} must be {what}")

        for field in ("width", "depth", "num_heads", "mlp_ratio", "cond_dim", "cond_len"):
            need(getattr(self, field) >= 1, field, ">= 1")
        need(self.num_points >= 1, "num_points", ">= 1")
        need(self.width % self.num_heads == 0, "num_heads", f"a divisor of width={self.width}")
        need(
            self.in_channels == 2 * self.out_channels,
            "in_channels",
            f"2 * out_channels = {2 * self.out_channels} (noisy goal + initial cloud per point)",
        )
        need(self.schedule in schedules.BUILDERS, "schedule", f"one of {tuple(schedules.BUILDERS)}")
        need(
            self.prediction_type in schedules.PREDICTION_TYPES,
            "prediction_type",
            f"one of {schedules.PREDICTION_TYPES}",
        )
        need(0.0 <= self.cond_drop_prob < 1.0, "cond_drop_prob", "in [0, 1)")
        need(
            1 <= self.sample_steps <= self.num_train_steps,
            "sample_steps",
            f"in [1, num_train_steps={self.num_train_steps}]",
        )
        need(self.clip_x0 is None or self.clip_x0 > 0, "clip_x0", "None or > 0")
        need(self.query_chunk >= 0, "query_chunk", ">= 0 (0: no chunking)")
        need(self.dtype in ("float32", "bfloat16", "float16"), "dtype", "float32/bfloat16/float16")

    def create(self, rngs: nnx.Rngs) -> "PointDiffusionTransformer":
        return PointDiffusionTransformer(self, rngs=rngs)

    def make_schedule(self) -> schedules.Schedule:
        return schedules.make(self.schedule, self.num_train_steps)

    def inputs_spec(self, batch_size: int = 1, num_points: int | None = None) -> dict:
        """The training batch `train_loss` takes, as ShapeDtypeStructs."""
        b, n = batch_size, self.num_points if num_points is None else num_points
        f32, cloud = jnp.float32, (batch_size, n, self.out_channels)
        return {
            "start": jax.ShapeDtypeStruct(cloud, f32),  # initial cloud, normalised xyzrgb
            "goal": jax.ShapeDtypeStruct(cloud, f32),  # goal cloud, same indices as start
            "point_mask": jax.ShapeDtypeStruct((b, n), jnp.bool_),  # real (not repeated) points
            "cond": jax.ShapeDtypeStruct((b, self.cond_len, self.cond_dim), f32),
            "cond_mask": jax.ShapeDtypeStruct((b, self.cond_len), jnp.bool_),
        }

    def fake_inputs(self, rng: jax.Array, batch_size: int = 1, num_points: int | None = None):
        """Random arrays of `inputs_spec`: clouds and conditioning in [-1, 1], masks all true."""
        spec = self.inputs_spec(batch_size, num_points)
        return _fake_inputs(rng, tuple((k, s.shape, s.dtype) for k, s in spec.items()))


@functools.partial(jax.jit, static_argnums=1)
def _fake_inputs(rng: jax.Array, spec: tuple[tuple[str, tuple, Any], ...]) -> dict:
    keys = jax.random.split(rng, len(spec))
    return {
        name: jnp.ones(shape, dtype)
        if dtype == jnp.bool_
        else jax.random.uniform(key, shape, dtype, -1.0, 1.0)
        for key, (name, shape, dtype) in zip(keys, spec, strict=True)
    }


POINT_DIFFUSION = PointDiffusionConfig()
POINT_DIFFUSION_DEBUG = PointDiffusionConfig(
    width=32, depth=2, num_heads=2, cond_dim=16, cond_len=4, num_points=64, sample_steps=8
)


def timestep_embedding(t: ArrayLike, dim: int, max_period: float = 10000.0) -> jax.Array:
    """Sinusoidal features of timesteps t: [B] -> [B, dim] (cosines then sines, as Point-E)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    return jnp.pad(emb, ((0, 0), (0, dim - 2 * half)))


class MLP(nnx.Module):
    def __init__(self, width: int, hidden: int, dtype, rngs: nnx.Rngs):
        self.fc1 = nnx.Linear(width, hidden, dtype=dtype, rngs=rngs)
        self.fc2 = nnx.Linear(hidden, width, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> [..., D]."""
        return self.fc2(jax.nn.gelu(self.fc1(x)))


class Attention(nnx.Module):
    """Multi-head self-attention with separate q, k, v and out projections (LoRA targets)."""

    def __init__(self, cfg: PointDiffusionConfig, dtype, rngs: nnx.Rngs):
        w = cfg.width
        self.num_heads, self.query_chunk = cfg.num_heads, cfg.query_chunk
        self.q, self.k, self.v, self.out = (
            nnx.Linear(w, w, dtype=dtype, rngs=rngs) for _ in range(4)
        )

    def __call__(self, x: jax.Array, key_mask: jax.Array) -> jax.Array:
        """x: [B, L, D], key_mask: [B, L] bool (True: may be attended to) -> [B, L, D]."""
        b, length, d = x.shape
        heads = lambda y: y.reshape(b, length, self.num_heads, d // self.num_heads)  # noqa: E731
        q, k, v = heads(self.q(x)), heads(self.k(x)), heads(self.v(x))
        mask = key_mask[:, None, None, :]
        chunk = self.query_chunk
        if chunk and length > chunk:
            pad = -length % chunk
            q = jnp.pad(q, ((0, 0), (0, pad), (0, 0), (0, 0)))
            q = jnp.moveaxis(q.reshape(b, -1, chunk, *q.shape[2:]), 1, 0)  # [C, B, chunk, N, H]
            o = lax.map(lambda qc: jax.nn.dot_product_attention(qc, k, v, mask=mask), q)
            o = jnp.moveaxis(o, 0, 1).reshape(b, -1, *o.shape[3:])[:, :length]
        else:
            o = jax.nn.dot_product_attention(q, k, v, mask=mask)
        return self.out(o.reshape(b, length, d))


class Block(nnx.Module):
    """Pre-LN transformer block: x + attn(ln_1(x)), then x + mlp(ln_2(x))."""

    def __init__(self, cfg: PointDiffusionConfig, dtype, rngs: nnx.Rngs):
        self.ln_1 = nnx.LayerNorm(cfg.width, dtype=dtype, rngs=rngs)
        self.attn = Attention(cfg, dtype, rngs)
        self.ln_2 = nnx.LayerNorm(cfg.width, dtype=dtype, rngs=rngs)
        self.mlp = MLP(cfg.width, cfg.mlp_ratio * cfg.width, dtype, rngs)

    def __call__(self, x: jax.Array, key_mask: jax.Array) -> jax.Array:
        x = x + self.attn(self.ln_1(x), key_mask)
        return x + self.mlp(self.ln_2(x))


class PointDiffusionTransformer(nnx.Module):
    """Denoiser over point clouds; see the module docstring. Parameters are float32."""

    def __init__(self, cfg: PointDiffusionConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        w = cfg.width
        self.input_proj = nnx.Linear(cfg.in_channels, w, dtype=dtype, rngs=rngs)
        self.time_mlp = MLP(w, cfg.mlp_ratio * w, dtype, rngs)
        self.cond_norm = nnx.LayerNorm(cfg.cond_dim, dtype=dtype, rngs=rngs)
        self.cond_proj = nnx.Linear(cfg.cond_dim, w, dtype=dtype, rngs=rngs)
        # Stands in for the whole conditioning of a dropped-out (unconditional) sample.
        self.null_embedding = nnx.Param(0.02 * jax.random.normal(rngs.params(), (w,)))
        self.ln_pre = nnx.LayerNorm(w, dtype=dtype, rngs=rngs)
        self.blocks = nnx.List([Block(cfg, dtype, rngs) for _ in range(cfg.depth)])
        self.ln_post = nnx.LayerNorm(w, dtype=dtype, rngs=rngs)
        zeros = nnx.initializers.zeros_init()
        head_init = dict(kernel_init=zeros) if cfg.zero_init_output else {}
        self.output_proj = nnx.Linear(w, cfg.out_channels, dtype=dtype, rngs=rngs, **head_init)

    def __call__(
        self,
        x_t: ArrayLike,
        t: ArrayLike,
        start: ArrayLike,
        cond: ArrayLike,
        cond_mask: ArrayLike,
        null_cond: ArrayLike | None = None,
        point_mask: ArrayLike | None = None,
    ) -> jax.Array:
        """Predict the noise (or velocity) on the goal cloud.

        x_t: [B, N, 6] noisy goal; t: [B] int timesteps; start: [B, N, 6] initial cloud;
        cond: [B, Lc, Dc]; cond_mask: [B, Lc] bool; null_cond: [B] bool, True replaces the
        conditioning by the learned null token (default all False); point_mask: [B, N] bool,
        False hides a padding point from every token (default all True). -> [B, N, 6] float32.
        """
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        c = cfg.out_channels
        check_shape("x_t", x_t, ("B", "N", c), batch=False)
        b, n = jnp.shape(x_t)[:2]
        check_shape("start", start, (b, n, c), batch=False)
        check_shape("t", t, (b,), batch=False)
        check_shape("cond", cond, (b, "Lc", cfg.cond_dim), batch=False)
        check_shape("cond_mask", cond_mask, (b, jnp.shape(cond)[1]), batch=False)
        null_cond = jnp.zeros((b,), bool) if null_cond is None else jnp.asarray(null_cond, bool)
        point_mask = jnp.ones((b, n), bool) if point_mask is None else jnp.asarray(point_mask, bool)
        check_shape("null_cond", null_cond, (b,), batch=False)
        check_shape("point_mask", point_mask, (b, n), batch=False)

        points = jnp.concatenate([jnp.asarray(x_t), jnp.asarray(start)], axis=-1).astype(dtype)
        points = self.input_proj(points)  # [B, N, W]
        time = self.time_mlp(timestep_embedding(t, cfg.width).astype(dtype))[:, None]  # [B, 1, W]
        cond_tokens = self.cond_proj(self.cond_norm(jnp.asarray(cond, dtype)))  # [B, Lc, W]
        # A dropped sample sees one null token in the first conditioning slot and nothing else.
        first = jnp.arange(cond_tokens.shape[1]) == 0
        null = self.null_embedding[...].astype(dtype)
        drop = null_cond[:, None, None]
        cond_tokens = jnp.where(drop & first[None, :, None], null, cond_tokens)
        cond_mask = jnp.where(null_cond[:, None], first[None, :], jnp.asarray(cond_mask, bool))

        h = jnp.concatenate([time, cond_tokens, points], axis=1)  # [B, 1 + Lc + N, W]
        key_mask = jnp.concatenate([jnp.ones((b, 1), bool), cond_mask, point_mask], axis=1)
        h = self.ln_pre(h)
        for block in self.blocks:
            h = block(h, key_mask)
        h = self.ln_post(h[:, -n:])
        return self.output_proj(h).astype(jnp.float32)


# ------------------------------------------------------------------------------------ data


@functools.partial(jax.jit, static_argnames="num_points")
def prepare_pair(
    start_points: ArrayLike,
    start_rgb: ArrayLike,
    start_valid: ArrayLike,
    goal_points: ArrayLike,
    goal_rgb: ArrayLike,
    goal_valid: ArrayLike,
    rng: jax.Array,
    num_points: int,
) -> dict[str, jax.Array]:
    """Normalise an index-aligned start / goal pair and draw the same points from both.

    points: [..., N, 3] world coordinates (table already removed); rgb: [..., N, 3] in [0, 1];
    valid: [..., N] bool. Both clouds go into the unit sphere fitted over start ∪ goal
    (`geometry.normalize_unit_sphere`), colours into [-1, 1]. `num_points` indices are drawn at
    random, without repeats, among the points valid in both clouds. Returns "start", "goal"
    [..., S, 6], "point_mask" [..., S] (False on slots that repeat earlier picks because fewer
    than S points were valid), "count" [...], and "center" [..., 3], "scale" [...] for `to_world`.
    """
    if num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    start_points, goal_points = jnp.asarray(start_points), jnp.asarray(goal_points)
    check_shape("start_points", start_points, ("N", 3))
    shape = start_points.shape
    for name, x, tail in (
        ("start_rgb", start_rgb, (3,)),
        ("start_valid", start_valid, ()),
        ("goal_points", goal_points, (3,)),
        ("goal_rgb", goal_rgb, (3,)),
        ("goal_valid", goal_valid, ()),
    ):
        check_shape(name, x, shape[:-1] + tail, batch=False)
    start_valid, goal_valid = jnp.asarray(start_valid, bool), jnp.asarray(goal_valid, bool)
    union_points = jnp.concatenate([start_points, goal_points], axis=-2)
    union_valid = jnp.concatenate([start_valid, goal_valid], axis=-1)
    start_n, center, scale = normalize_unit_sphere(
        start_points, start_valid, union_points, union_valid
    )
    goal_n, _, _ = normalize_unit_sphere(goal_points, goal_valid, union_points, union_valid)

    both = start_valid & goal_valid
    n = shape[-2]
    scores = jnp.where(both, jax.random.uniform(rng, both.shape), -1.0)
    _, picks = lax.top_k(scores, min(num_points, n))  # valid points first, in random order
    count = jnp.minimum(jnp.sum(both, axis=-1), num_points).astype(jnp.int32)
    slot = jnp.arange(num_points)
    indices = jnp.take_along_axis(picks, slot % jnp.maximum(count, 1)[..., None], axis=-1)

    def cloud(points, rgb):
        xyzrgb = jnp.concatenate([points, 2.0 * jnp.asarray(rgb, points.dtype) - 1.0], axis=-1)
        return gather_points(xyzrgb, indices)

    return {
        "start": cloud(start_n, start_rgb),
        "goal": cloud(goal_n, goal_rgb),
        "point_mask": slot < count[..., None],
        "count": count,
        "center": center,
        "scale": scale,
    }


def to_world(cloud: ArrayLike, center: ArrayLike, scale: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """A normalised cloud [..., S, 6] -> (points [..., S, 3] in the world, rgb [..., S, 3] in
    [0, 1]); the inverse of `prepare_pair` with its "center" and "scale"."""
    cloud = jnp.asarray(cloud, jnp.float32)
    check_shape("cloud", cloud, ("S", 6))
    points = denormalize_unit_sphere(cloud[..., :3], center, scale)
    return points, jnp.clip((cloud[..., 3:] + 1.0) / 2.0, 0.0, 1.0)


# ------------------------------------------------------------------------------------ training


def train_loss(
    model: PointDiffusionTransformer, batch: dict[str, jax.Array], rng: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Denoising loss on a batch of `inputs_spec` (point_mask optional); float32 scalar + metrics.

    Draws uniform timesteps, Gaussian noise and the conditioning dropout from `rng`.
    """
    missing = {"start", "goal", "cond", "cond_mask"} - set(batch)
    if missing:
        raise KeyError(f"train_loss batch lacks {sorted(missing)}; it has {sorted(batch)}")
    cfg = model.cfg
    schedule = cfg.make_schedule()
    goal = jnp.asarray(batch["goal"], jnp.float32)
    b = goal.shape[0]
    rng_t, rng_noise, rng_drop = jax.random.split(rng, 3)
    t = jax.random.randint(rng_t, (b,), 0, cfg.num_train_steps)
    noise = jax.random.normal(rng_noise, goal.shape)
    null_cond = jax.random.bernoulli(rng_drop, cfg.cond_drop_prob, (b,))
    point_mask = batch.get("point_mask")
    prediction = model(
        schedule.add_noise(goal, noise, t),
        t,
        batch["start"],
        batch["cond"],
        batch["cond_mask"],
        null_cond=null_cond,
        point_mask=point_mask,
    )
    return denoising_loss(
        schedule, prediction, goal, noise, t, cfg.prediction_type, mask=point_mask
    )


def sample(
    model: PointDiffusionTransformer,
    start: ArrayLike,
    cond: ArrayLike,
    cond_mask: ArrayLike,
    rng: jax.Array,
    *,
    point_mask: ArrayLike | None = None,
    guidance_scale: float | jax.Array | None = None,
    sampler: samplers.SamplerConfig | None = None,
) -> jax.Array:
    """Goal clouds [B, N, 6] for initial clouds start: [B, N, 6] (any N) under cond [B, Lc, Dc].

    Defaults: DDIM (eta 0) over the config's 64 steps with guidance scale 2 on the conditioning
    (the initial cloud is kept in both branches); a Python scale of 1 skips the unconditional
    branch. Call inside `jax.jit` (nnx.merge the model there); `rng` draws x_T and any step noise.
    """
    cfg = model.cfg
    start = jnp.asarray(start, jnp.float32)
    check_shape("start", start, ("B", "N", cfg.out_channels), batch=False)
    b, n = start.shape[:2]
    scale = cfg.guidance_scale if guidance_scale is None else guidance_scale
    if sampler is None:
        sampler = samplers.SamplerConfig(num_steps=cfg.sample_steps, clip_x0=cfg.clip_x0)
    point_mask = jnp.ones((b, n), bool) if point_mask is None else jnp.asarray(point_mask, bool)
    conditioning: dict[str, Any] = {
        "start": start,
        "cond": jnp.asarray(cond),
        "cond_mask": jnp.asarray(cond_mask, bool),
        "null": jnp.zeros((b,), bool),
        "point_mask": point_mask,
    }

    def denoise(x_t, t, c):
        return model(x_t, t, c["start"], c["cond"], c["cond_mask"], c["null"], c["point_mask"])

    if isinstance(scale, int | float) and scale == 1.0:
        model_fn = samplers.conditional(denoise, conditioning)
    else:
        uncond = dict(conditioning, null=jnp.ones((b,), bool))
        model_fn = samplers.guided(denoise, conditioning, uncond, scale)
    rng_init, rng_steps = jax.random.split(rng)
    x_T = jax.random.normal(rng_init, (b, n, cfg.out_channels))
    schedule = cfg.make_schedule()
    return samplers.sample(sampler, model_fn, schedule, x_T, rng_steps, cfg.prediction_type)
