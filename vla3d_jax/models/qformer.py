"""The Q-Former: learned queries that read 3D point features by cross-attention and hand a fixed
number of scene embeddings to the LLM.

BERT layout, as in BLIP-2 (so that `convert.blip2_qformer` can load its weights): post-LayerNorm
blocks of self-attention over the queries, cross-attention onto the point features (every
`cross_attention_freq`-th block, from block 0), and a GELU MLP; dense layers and LayerNorms carry
biases; a final linear projection to the LLM width.
"""

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx

from vla3d_jax.geometry import check_shape

_INIT = nnx.initializers.normal(0.02)  # BERT's initialiser for dense layers and queries


@dataclasses.dataclass(frozen=True)
class QFormerConfig:
    """Q-Former sizes. Width, depth, heads and MLP default to BLIP-2's (BERT-base)."""

    num_queries: int = 32  # learned query tokens handed to the LLM
    width: int = 768  # hidden size of the query stream
    depth: int = 12  # transformer blocks
    num_heads: int = 12  # attention heads (width must divide by it)
    mlp_dim: int = 3072  # hidden size of each block's MLP
    cross_attention_freq: int = 1  # blocks 0, f, 2f, ... cross-attend (BLIP-2 checkpoints: 2)
    encoder_width: int = 256  # width of the point features (Encoder3DConfig.feature_dim)
    out_width: int = 2048  # LLM width the outputs are projected to (FlanT5-XL: 2048)
    dropout: float = 0.1  # on the query embeddings and on every block's residual branches
    layer_norm_eps: float = 1e-12  # BERT / BLIP-2 value
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        for field in (
            "num_queries", "width", "depth", "num_heads", "mlp_dim", "cross_attention_freq",
            "encoder_width", "out_width",
        ):  # fmt: skip
            if getattr(self, field) < 1:
                raise ValueError(f"QFormerConfig.{field} must be >= 1, got {getattr(self, field)}")
        if self.width % self.num_heads:
            raise ValueError(
                f"QFormerConfig.width={self.width} must be a multiple of num_heads={self.num_heads}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"QFormerConfig.dropout must be in [0, 1), got {self.dropout}")
        jnp.dtype(self.dtype)  # raises on an unknown dtype name

    def has_cross_attention(self, layer: int) -> bool:
        return layer % self.cross_attention_freq == 0

    def create(self, rngs: nnx.Rngs) -> "QFormer":
        return QFormer(self, rngs=rngs)

    def inputs_spec(self, batch: int, num_points: int) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes and dtypes of `QFormer.__call__`'s inputs for `batch` scenes of N points."""
        return {
            "point_feats": jax.ShapeDtypeStruct(
                (batch, num_points, self.encoder_width), jnp.float32
            ),
            "mask": jax.ShapeDtypeStruct((batch, num_points), jnp.bool_),
        }

    def fake_inputs(self, batch: int, num_points: int, seed: int = 0) -> dict[str, jax.Array]:
        """Random features; each scene keeps a random number (at least one) of valid points."""
        k_feats, k_count = jax.random.split(jax.random.key(seed))
        feats = jax.random.normal(k_feats, (batch, num_points, self.encoder_width))
        count = jax.random.randint(k_count, (batch, 1), 1, num_points + 1)
        return {"point_feats": feats, "mask": jnp.arange(num_points) < count}


def _dropout(x: jax.Array, rate: float, rng: jax.Array | None) -> jax.Array:
    """Inverted dropout; the identity without `rng` (evaluation) or at rate 0."""
    if rng is None or rate == 0.0:
        return x
    keep = jax.random.bernoulli(rng, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0).astype(x.dtype)


def _fold(rng: jax.Array | None, i: int) -> jax.Array | None:
    return None if rng is None else jax.random.fold_in(rng, i)


class Attention(nnx.Module):
    """Multi-head attention with biased query / key / value / output projections."""

    def __init__(self, cfg: QFormerConfig, kv_features: int, *, rngs: nnx.Rngs):
        self.num_heads = cfg.num_heads
        dense = dict(dtype=jnp.dtype(cfg.dtype), kernel_init=_INIT, rngs=rngs)
        self.query = nnx.Linear(cfg.width, cfg.width, **dense)
        self.key = nnx.Linear(kv_features, cfg.width, **dense)
        self.value = nnx.Linear(kv_features, cfg.width, **dense)
        self.out = nnx.Linear(cfg.width, cfg.width, **dense)

    def __call__(self, x: jax.Array, kv: jax.Array, kv_mask: jax.Array | None) -> jax.Array:
        """x: [B, T, D] attends to kv: [B, S, E] where kv_mask: [B, S] (None: all) -> [B, T, D].

        A row whose keys are all masked attends to nothing: its output is the projection of a
        zero context (the out bias), not an average over masked keys.
        """

        def heads(y: jax.Array) -> jax.Array:  # [B, T, D] -> [B, T, H, D / H]
            return y.reshape(y.shape[:-1] + (self.num_heads, -1))

        q, k, v = heads(self.query(x)), heads(self.key(kv)), heads(self.value(kv))
        mask = None if kv_mask is None else kv_mask[:, None, None, :]
        context = jax.nn.dot_product_attention(q, k, v, mask=mask)  # [B, T, H, Dh]
        if kv_mask is not None:
            context = jnp.where(jnp.any(kv_mask, axis=-1)[:, None, None, None], context, 0)
        return self.out(context.reshape(x.shape[:-1] + (-1,)))


class QFormerLayer(nnx.Module):
    """Post-LN block: self-attention, optional cross-attention, GELU MLP, each residual."""

    def __init__(self, cfg: QFormerConfig, cross: bool, *, rngs: nnx.Rngs):
        self.rate = cfg.dropout
        dtype = jnp.dtype(cfg.dtype)
        norm = dict(epsilon=cfg.layer_norm_eps, dtype=dtype, rngs=rngs)
        dense = dict(dtype=dtype, kernel_init=_INIT, rngs=rngs)
        self.self_attn = Attention(cfg, cfg.width, rngs=rngs)
        self.self_norm = nnx.LayerNorm(cfg.width, **norm)
        self.cross_attn = Attention(cfg, cfg.encoder_width, rngs=rngs) if cross else None
        self.cross_norm = nnx.LayerNorm(cfg.width, **norm) if cross else None
        self.mlp_in = nnx.Linear(cfg.width, cfg.mlp_dim, **dense)
        self.mlp_out = nnx.Linear(cfg.mlp_dim, cfg.width, **dense)
        self.mlp_norm = nnx.LayerNorm(cfg.width, **norm)

    def __call__(
        self, x: jax.Array, feats: jax.Array, mask: jax.Array, rng: jax.Array | None
    ) -> jax.Array:
        """x: [B, Q, D]; feats: [B, N, E]; mask: [B, N] -> [B, Q, D]."""
        x = self.self_norm(x + _dropout(self.self_attn(x, x, None), self.rate, _fold(rng, 0)))
        if self.cross_attn is not None:
            y = _dropout(self.cross_attn(x, feats, mask), self.rate, _fold(rng, 1))
            x = self.cross_norm(x + y)
        # BERT's GELU is the exact (erf) one.
        y = self.mlp_out(jax.nn.gelu(self.mlp_in(x), approximate=False))
        return self.mlp_norm(x + _dropout(y, self.rate, _fold(rng, 2)))


class QFormer(nnx.Module):
    """Point features -> `num_queries` embeddings of the LLM width."""

    def __init__(self, cfg: QFormerConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        self.query_tokens = nnx.Param(_INIT(rngs.params(), (cfg.num_queries, cfg.width)))
        self.input_norm = nnx.LayerNorm(
            cfg.width, epsilon=cfg.layer_norm_eps, dtype=dtype, rngs=rngs
        )
        self.layers = nnx.List(
            QFormerLayer(cfg, cfg.has_cross_attention(i), rngs=rngs) for i in range(cfg.depth)
        )
        self.proj = nnx.Linear(cfg.width, cfg.out_width, dtype=dtype, kernel_init=_INIT, rngs=rngs)

    def encode(
        self, point_feats: jax.Array, mask: jax.Array, *, rng: jax.Array | None = None
    ) -> jax.Array:
        """point_feats: [B, N, E], mask: [B, N] bool -> query states [B, Q, width].

        `rng` turns dropout on (training); without it the forward pass is deterministic.
        """
        cfg = self.cfg
        if jnp.ndim(point_feats) != 3 or jnp.shape(point_feats)[-1] != cfg.encoder_width:
            raise ValueError(
                f"point_feats must have shape [B, N, QFormerConfig.encoder_width="
                f"{cfg.encoder_width}], got {jnp.shape(point_feats)}"
            )
        check_shape("mask", mask, point_feats.shape[:2], batch=False)
        feats = jnp.asarray(point_feats, cfg.dtype)
        batch = feats.shape[0]
        x = jnp.broadcast_to(self.query_tokens[...], (batch,) + self.query_tokens.shape)
        x = _dropout(self.input_norm(x.astype(cfg.dtype)), cfg.dropout, _fold(rng, cfg.depth))
        for i, layer in enumerate(self.layers):
            x = layer(x, feats, jnp.asarray(mask, bool), _fold(rng, i))
        return x

    def __call__(
        self, point_feats: jax.Array, mask: jax.Array, *, rng: jax.Array | None = None
    ) -> jax.Array:
        """point_feats: [B, N, E], mask: [B, N] bool -> scene embeddings [B, Q, out_width]."""
        return self.proj(self.encode(point_feats, mask, rng=rng))
