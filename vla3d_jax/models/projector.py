"""The projector of the alignment stage (paper §4.3.2): LLM decoder states over a goal span ->
the conditioning sequence of a goal diffusion model.

A goal answer reads `<image> INSTRUCTION </image>` or `<pcd> INSTRUCTION </pcd>`; `goal_span`
finds, per sample, the tokens strictly between the opening token and its closing one, and the
modality the opening token names. The projector embeds those tokens' decoder states (optionally
with their input embeddings), lets `num_queries` learned query tokens and the span attend to each
other in a few pre-LN transformer blocks (span tokens outside the mask are never attended to),
and reads the queries out through one linear head per modality into that diffusion model's
conditioning width:

    cfg = ProjectorConfig(num_queries=16)
    proj = cfg.create(llm_dim=512, out_dims={"image": 768, "pcd": 768}, rngs=nnx.Rngs(0))
    cond, cond_mask = proj(states, span_mask, "image")        # [B, Q, 768], [B, Q]

The output has a fixed length Q whatever the span's length (every query is valid, so
`cond_mask` is all True; an empty span leaves the queries attending to themselves).
"""

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
from flax import nnx

from vla3d_jax.geometry import check_shape

MODALITIES = ("image", "pcd")  # head names; `goal_span`'s modality ids are 1 + index (0: none)
NO_GOAL, IMAGE, PCD = 0, 1, 2
_INIT = nnx.initializers.normal(0.02)


@dataclasses.dataclass(frozen=True)
class ProjectorConfig:
    """Sizes of the projector; its input and output widths come from the models it joins."""

    num_queries: int = 16  # Q: learned query tokens = length of the conditioning sequence
    width: int = 256  # token width inside the projector
    depth: int = 2  # pre-LN transformer blocks over [queries; span]
    num_heads: int = 4  # attention heads (width must divide by them)
    mlp_ratio: int = 4  # hidden width of each block's MLP, in multiples of width
    use_embeddings: bool = True  # also read the span tokens' input embeddings beside their states
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        for field in ("num_queries", "width", "depth", "num_heads", "mlp_ratio"):
            value = getattr(self, field)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ProjectorConfig.{field} must be an int >= 1, got {value!r}")
        if self.width % self.num_heads:
            raise ValueError(
                f"ProjectorConfig.width={self.width} must be a multiple of "
                f"num_heads={self.num_heads}"
            )
        try:
            floating = jnp.issubdtype(jnp.dtype(self.dtype), jnp.floating)
        except TypeError:
            floating = False
        if not floating:
            raise ValueError(f"ProjectorConfig.dtype={self.dtype!r} is not a float dtype name")

    def create(self, llm_dim: int, out_dims: Mapping[str, int], *, rngs: nnx.Rngs) -> "Projector":
        return Projector(self, llm_dim, out_dims, rngs=rngs)


def goal_span(
    ids: jax.Array, valid: jax.Array, open_ids: tuple[int, int], close_ids: tuple[int, int]
) -> tuple[jax.Array, jax.Array]:
    """The goal span of each row and the modality its opening token names.

    ids: [B, L] answer (or generated) token ids; valid: [B, L] bool (real tokens, EOS excluded);
    open_ids / close_ids: the ids of (`<image>`, `<pcd>`) and (`</image>`, `</pcd>`). The span
    of a row runs strictly between its first opening token and the first matching closing token
    after it (to the row's end when none follows). Returns span [B, L] bool and modality [B]
    int32: IMAGE, PCD, or NO_GOAL for a row with no opening token (its span is empty).
    """
    ids, valid = jnp.asarray(ids), jnp.asarray(valid, bool)
    if ids.ndim != 2 or valid.shape != ids.shape:
        raise ValueError(f"ids and valid must both be [B, L], got {ids.shape}, {valid.shape}")
    is_image, is_pcd = ids == open_ids[0], ids == open_ids[1]
    opens = (is_image | is_pcd) & valid
    has_open = opens.any(axis=-1)
    first = jnp.argmax(opens, axis=-1)  # [B]
    image_first = jnp.take_along_axis(is_image, first[:, None], axis=-1)[:, 0]
    modality = jnp.where(has_open, jnp.where(image_first, IMAGE, PCD), NO_GOAL).astype(jnp.int32)
    close = jnp.where(modality == IMAGE, close_ids[0], close_ids[1])
    pos = jnp.arange(ids.shape[1])
    after = pos[None, :] > first[:, None]
    closes = (ids == close[:, None]) & after & valid
    end = jnp.where(closes.any(axis=-1), jnp.argmax(closes, axis=-1), ids.shape[1])
    span = after & (pos[None, :] < end[:, None]) & valid & has_open[:, None]
    return span, modality


class _Block(nnx.Module):
    """Pre-LN self-attention + MLP block. x: [B, T, W], key_mask: [B, T] -> [B, T, W]."""

    def __init__(self, cfg: ProjectorConfig, *, rngs: nnx.Rngs):
        w, dtype = cfg.width, jnp.dtype(cfg.dtype)
        dense = dict(dtype=dtype, kernel_init=_INIT, rngs=rngs)
        self.heads = cfg.num_heads
        self.ln_1 = nnx.LayerNorm(w, dtype=dtype, rngs=rngs)
        self.qkv = nnx.Linear(w, 3 * w, **dense)
        self.out = nnx.Linear(w, w, **dense)
        self.ln_2 = nnx.LayerNorm(w, dtype=dtype, rngs=rngs)
        self.fc1 = nnx.Linear(w, cfg.mlp_ratio * w, **dense)
        self.fc2 = nnx.Linear(cfg.mlp_ratio * w, w, **dense)

    def __call__(self, x: jax.Array, key_mask: jax.Array) -> jax.Array:
        b, t, w = x.shape
        q, k, v = jnp.split(self.qkv(self.ln_1(x)), 3, axis=-1)
        heads = lambda y: y.reshape(b, t, self.heads, w // self.heads)  # noqa: E731
        o = jax.nn.dot_product_attention(
            heads(q), heads(k), heads(v), mask=key_mask[:, None, None, :]
        )
        x = x + self.out(o.reshape(b, t, w))
        return x + self.fc2(jax.nn.gelu(self.fc1(self.ln_2(x))))


class Projector(nnx.Module):
    """Learned queries + transformer blocks over the goal span + one head per modality."""

    def __init__(
        self, cfg: ProjectorConfig, llm_dim: int, out_dims: Mapping[str, int], *, rngs: nnx.Rngs
    ):
        unknown = set(out_dims) - set(MODALITIES)
        if unknown or not out_dims:
            raise ValueError(
                f"Projector out_dims must map some of {MODALITIES} to widths, got {dict(out_dims)}"
            )
        for name, dim in {"llm_dim": llm_dim, **out_dims}.items():
            if not isinstance(dim, int) or dim < 1:
                raise ValueError(f"Projector: {name} must be an int >= 1, got {dim!r}")
        self.cfg, self.llm_dim = cfg, llm_dim
        self.out_dims = dict(out_dims)
        dtype = jnp.dtype(cfg.dtype)
        in_dim = 2 * llm_dim if cfg.use_embeddings else llm_dim
        self.in_norm = nnx.LayerNorm(in_dim, dtype=dtype, rngs=rngs)
        self.in_proj = nnx.Linear(in_dim, cfg.width, dtype=dtype, kernel_init=_INIT, rngs=rngs)
        self.queries = nnx.Param(_INIT(rngs.params(), (cfg.num_queries, cfg.width)))
        self.blocks = nnx.List([_Block(cfg, rngs=rngs) for _ in range(cfg.depth)])
        self.out_norm = nnx.LayerNorm(cfg.width, dtype=dtype, rngs=rngs)
        self.heads = nnx.Dict(
            {
                name: nnx.Linear(cfg.width, dim, dtype=dtype, kernel_init=_INIT, rngs=rngs)
                for name, dim in self.out_dims.items()
            }
        )

    def encode(
        self, states: jax.Array, span_mask: jax.Array, embeddings: jax.Array | None = None
    ) -> jax.Array:
        """The query outputs before any head: states [B, L, D] decoder states, span_mask [B, L]
        bool, embeddings [B, L, D] (the tokens' input embeddings, needed with
        `use_embeddings`) -> [B, Q, width] float32."""
        cfg = self.cfg
        check_shape("states", states, ("B", "L", self.llm_dim), batch=False)
        b, length = states.shape[:2]
        check_shape("span_mask", span_mask, (b, length), batch=False)
        x = jnp.asarray(states)
        if cfg.use_embeddings:
            if embeddings is None:
                raise ValueError("ProjectorConfig.use_embeddings needs the span's embeddings")
            check_shape("embeddings", embeddings, (b, length, self.llm_dim), batch=False)
            x = jnp.concatenate([x, jnp.asarray(embeddings, x.dtype)], axis=-1)
        dtype = jnp.dtype(cfg.dtype)
        span = jnp.asarray(span_mask, bool)
        # Masked tokens are also zeroed, so no NaN or inf outside the span can leak through.
        x = jnp.where(span[..., None], x.astype(dtype), 0)
        tokens = self.in_proj(self.in_norm(x))
        queries = jnp.broadcast_to(self.queries[...].astype(dtype), (b,) + self.queries.shape)
        h = jnp.concatenate([queries, tokens], axis=1)  # [B, Q + L, W]
        key_mask = jnp.concatenate([jnp.ones((b, cfg.num_queries), bool), span], axis=1)
        for block in self.blocks:
            h = block(h, key_mask)
        return self.out_norm(h[:, : cfg.num_queries]).astype(jnp.float32)

    def head(self, encoded: jax.Array, modality: str) -> tuple[jax.Array, jax.Array]:
        """encoded [B, Q, width] -> (cond [B, Q, out_dims[modality]] float32, cond_mask [B, Q])."""
        if modality not in self.out_dims:
            raise ValueError(
                f"the projector has no {modality!r} head; heads: {sorted(self.out_dims)}"
            )
        cond = self.heads[modality](encoded.astype(jnp.dtype(self.cfg.dtype)))
        return cond.astype(jnp.float32), jnp.ones(cond.shape[:2], bool)

    def __call__(
        self,
        states: jax.Array,
        span_mask: jax.Array,
        modality: str,
        embeddings: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """Decoder states [B, L, D] over span_mask [B, L] -> the `modality` model's conditioning
        (cond [B, Q, Dc], cond_mask [B, Q] bool)."""
        return self.head(self.encode(states, span_mask, embeddings), modality)
