"""Small building blocks of the T5 family: RMSNorm, bias-free Dense, the gated-GELU MLP, attention
over `jax.nn.dot_product_attention` with its q/k/v/o projections, and relative position buckets.

Parameters are stored in `param_dtype` (float32) and cast to the compute `dtype` at use; norms and
attention softmax run in float32 whatever the compute dtype.
"""

import math

import jax
import jax.numpy as jnp
from flax import nnx
from jax.typing import DTypeLike


def normal_init(std: float) -> nnx.Initializer:
    """A N(0, std^2) initializer; T5 derives each std from fan-in (see Attention, GatedMLP)."""
    return nnx.initializers.normal(stddev=std)


class RMSNorm(nnx.Module):
    """T5 layer norm: `x / sqrt(mean(x^2) + eps) * scale`, no mean subtraction, no bias.

    Computed in float32; the result is cast to `dtype`.
    """

    def __init__(
        self,
        dim: int,
        *,
        eps: float = 1e-6,
        dtype: DTypeLike = jnp.float32,
        param_dtype: DTypeLike = jnp.float32,
    ):
        self.eps, self.dtype = eps, dtype
        self.scale = nnx.Param(jnp.ones((dim,), param_dtype))

    def inv_rms(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> 1 / sqrt(mean(x^2) + eps) [..., 1], float32."""
        x = x.astype(jnp.float32)
        return jax.lax.rsqrt(jnp.mean(jnp.square(x), axis=-1, keepdims=True) + self.eps)

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [..., D] -> [..., D] in `dtype`."""
        x = x.astype(jnp.float32) * self.inv_rms(x)
        return (x * self.scale[...].astype(jnp.float32)).astype(self.dtype)


class Dense(nnx.Module):
    """Bias-free linear layer `x @ kernel`, kernel [in, out] (a torch Linear weight transposed)."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        std: float,
        rngs: nnx.Rngs,
        dtype: DTypeLike = jnp.float32,
        param_dtype: DTypeLike = jnp.float32,
    ):
        self.dtype = dtype
        self.kernel = nnx.Param(normal_init(std)(rngs.params(), (in_dim, out_dim), param_dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: [..., I] -> [..., O] in `dtype`."""
        return jnp.einsum(
            "...i,io->...o", x.astype(self.dtype), self.kernel[...].astype(self.dtype)
        )


class GatedMLP(nnx.Module):
    """T5 v1.1 / FlanT5 feed-forward: `wo(gelu_tanh(wi_0 x) * wi_1 x)` with dropout before `wo`.

    The tanh-approximate GELU is Hugging Face's "gelu_new" (`feed_forward_proj="gated-gelu"`).
    """

    def __init__(
        self,
        d_model: int,
        d_ff: int,
        *,
        dropout_rate: float,
        rngs: nnx.Rngs,
        dtype: DTypeLike = jnp.float32,
        param_dtype: DTypeLike = jnp.float32,
    ):
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.wi_0 = Dense(d_model, d_ff, std=d_model**-0.5, **kw)
        self.wi_1 = Dense(d_model, d_ff, std=d_model**-0.5, **kw)
        self.wo = Dense(d_ff, d_model, std=d_ff**-0.5, **kw)
        self.dropout = nnx.Dropout(dropout_rate)

    def __call__(self, x: jax.Array, *, rngs: nnx.Rngs | None = None) -> jax.Array:
        """x: [..., D] -> [..., D]. Dropout is active only when `rngs` (a "dropout" stream) is
        given."""
        h = jax.nn.gelu(self.wi_0(x), approximate=True) * self.wi_1(x)
        return self.wo(self.dropout(h, deterministic=rngs is None, rngs=rngs))


def attend(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    bias: jax.Array | None = None,
    mask: jax.Array | None = None,
) -> jax.Array:
    """Multi-head attention without logit scaling (T5 folds the 1/sqrt(d) into its init).

    q: [B, T, N, H]; k, v: [B, S, N, H]; bias: additive, broadcastable to [B, N, T, S] (the
    relative position bias); mask: bool, broadcastable to [B, N, T, S], True where a query may
    attend. Returns [B, T, N, H]. Logits and softmax are float32. The implementation is left to
    JAX's default so it runs on CPU, GPU and TPU. A query whose keys are all masked gets a uniform
    average instead of NaN.
    """
    if mask is not None and mask.dtype != jnp.bool_:
        raise ValueError(f"attention mask must be bool, got {mask.dtype}")
    if bias is not None:
        bias = bias.astype(jnp.float32)
    return jax.nn.dot_product_attention(q, k, v, bias=bias, mask=mask, scale=1.0)


class Attention(nnx.Module):
    """Bias-free multi-head attention projections (HF names q, k, v, o) with T5's initialisation
    (the query std carries the 1/sqrt(d_kv) that `attend` does not apply)."""

    def __init__(
        self,
        d_model: int,
        num_heads: int,
        d_kv: int,
        *,
        rngs: nnx.Rngs,
        dtype: DTypeLike = jnp.float32,
        param_dtype: DTypeLike = jnp.float32,
    ):
        inner = num_heads * d_kv
        kw = dict(rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.num_heads = num_heads
        self.q = Dense(d_model, inner, std=(d_model * d_kv) ** -0.5, **kw)
        self.k = Dense(d_model, inner, std=d_model**-0.5, **kw)
        self.v = Dense(d_model, inner, std=d_model**-0.5, **kw)
        self.o = Dense(inner, d_model, std=inner**-0.5, **kw)

    def _heads(self, x: jax.Array) -> jax.Array:  # [B, T, N*H] -> [B, T, N, H]
        return x.reshape(*x.shape[:-1], self.num_heads, -1)

    def query(self, x: jax.Array) -> jax.Array:
        """x: [B, T, D] -> [B, T, N, H]."""
        return self._heads(self.q(x))

    def keys_values(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        """x: [B, S, D] -> k, v: [B, S, N, H]."""
        return self._heads(self.k(x)), self._heads(self.v(x))

    def out(self, q, k, v, bias, mask) -> jax.Array:
        """Attend and project: q [B, T, N, H], k, v [B, S, N, H] -> [B, T, D]."""
        ctx = attend(q, k, v, bias=bias, mask=mask)
        return self.o(ctx.reshape(*ctx.shape[:-2], -1))

    def __call__(self, x, kv_x, bias, mask) -> jax.Array:
        """x: [B, T, D] queries, kv_x: [B, S, D] keys/values -> [B, T, D]."""
        return self.out(self.query(x), *self.keys_values(kv_x), bias, mask)


def relative_position_bucket(
    relative_position: jax.Array, *, bidirectional: bool, num_buckets: int, max_distance: int
) -> jax.Array:
    """T5's bucket of `key_pos - query_pos` (int array, any shape) -> int32 of the same shape.

    Half the buckets hold exact distances, the rest log-spaced distances up to `max_distance`
    (beyond it, the last bucket). Bidirectional (encoder) gives keys after the query their own
    half of the buckets; causal (decoder) maps every key after the query to bucket 0. The log is
    float32, as in the reference implementation, so bucket edges agree.
    """
    rel = jnp.asarray(relative_position, jnp.int32)
    if bidirectional:
        num_buckets //= 2
        offset, dist = jnp.where(rel > 0, num_buckets, 0), jnp.abs(rel)
    else:
        offset, dist = 0, -jnp.minimum(rel, 0)
    max_exact = num_buckets // 2
    ratio = jnp.maximum(dist, 1).astype(jnp.float32) / max_exact  # the max() keeps log finite
    scaled = jnp.log(ratio) / math.log(max_distance / max_exact) * (num_buckets - max_exact)
    large = jnp.minimum(max_exact + scaled.astype(jnp.int32), num_buckets - 1)
    return (offset + jnp.where(dist < max_exact, dist, large)).astype(jnp.int32)
