"""The T5 v1.1 / FlanT5 encoder-decoder LLM: config with named presets, the NNX model (in the exact
Hugging Face layout, so FlanT5 weights load through `convert/t5_hf.py`), a KV-cached decode step
for generation, and the token loss.

The VLA model calls `embed`, splices scene embeddings into the sequence, then calls `encode` on
embeddings. Dropout is active only when a call is given `rngs` with a "dropout" stream.
"""

import contextlib
import contextvars
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.experimental.layout import Layout, with_layout_constraint

from vla3d_jax.models.layers import (
    Attention,
    Dense,
    GatedMLP,
    RMSNorm,
    normal_init,
    relative_position_bucket,
)


@dataclasses.dataclass(frozen=True)
class T5Config:
    """T5 v1.1 hyper-parameters (field names follow Hugging Face's `T5Config` where they exist)."""

    vocab_size: int = 32128  # rows of `shared` and `lm_head` (FlanT5 pads 32100 pieces to 32128)
    d_model: int = 512  # residual stream width
    d_kv: int = 64  # per-head width of queries, keys and values
    num_heads: int = 6
    d_ff: int = 1024  # hidden width of the gated-GELU MLP
    num_encoder_layers: int = 8
    num_decoder_layers: int = 8
    relative_attention_num_buckets: int = 32  # position buckets (the encoder halves them)
    relative_attention_max_distance: int = 128  # distances beyond this share the last bucket
    dropout_rate: float = 0.1  # on embeddings, residual branches, MLP hidden and final outputs
    dtype: str = "float32"  # compute dtype, e.g. "bfloat16"; norms, softmax and loss stay float32
    param_dtype: str = "float32"
    # Embed token ids as one_hot(ids) @ table instead of a row gather. Same values; the gradient
    # becomes a matrix product instead of a scatter-add, which on a GPU serialises on the rows
    # many tokens share (answers repeat a few action tokens): with a 1200-id vocabulary the
    # scatter took 10.9 ms of a 108 ms train step at batch 256 on one H200. It costs
    # 2 * tokens * vocab_size * d_model FLOPs each way, so it suits small vocabularies.
    one_hot_embed: bool = False
    pad_id: int = 0
    eos_id: int = 1
    decoder_start_id: int = 0  # T5 starts decoding from the pad id

    def __post_init__(self):
        for name in ("dtype", "param_dtype"):
            try:
                dtype = jnp.dtype(getattr(self, name))
            except TypeError as err:
                raise ValueError(f"T5Config.{name}={getattr(self, name)!r} is not a dtype") from err
            if not jnp.issubdtype(dtype, jnp.floating):
                raise ValueError(f"T5Config.{name} must be a float dtype, got {dtype}")
            object.__setattr__(self, name, dtype.name)  # jnp.bfloat16 and "bfloat16" both work
        sizes = (
            "vocab_size d_model d_kv num_heads d_ff num_encoder_layers num_decoder_layers "
            "relative_attention_max_distance"
        )
        for name in sizes.split():
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(
                    f"T5Config.{name} must be a positive int, got {getattr(self, name)}"
                )
        buckets = self.relative_attention_num_buckets
        if not isinstance(buckets, int) or buckets < 4 or buckets % 2:
            raise ValueError(
                f"T5Config.relative_attention_num_buckets must be an even int >= 4, got {buckets}"
            )
        if self.relative_attention_max_distance <= buckets // 2:
            raise ValueError(
                f"T5Config.relative_attention_max_distance={self.relative_attention_max_distance} "
                f"must exceed half the buckets ({buckets // 2}), the exact-distance range"
            )
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ValueError(f"T5Config.dropout_rate must be in [0, 1), got {self.dropout_rate}")
        for name in ("pad_id", "eos_id", "decoder_start_id"):
            if not 0 <= getattr(self, name) < self.vocab_size:
                raise ValueError(
                    f"T5Config.{name}={getattr(self, name)} is outside the "
                    f"vocabulary [0, {self.vocab_size})"
                )

    @classmethod
    def debug(cls, vocab_size: int = 1100) -> "T5Config":
        """A tiny model for CPU tests (room for the 779 interaction tokens by default)."""
        return cls(
            vocab_size=vocab_size,
            d_model=32,
            d_kv=8,
            num_heads=4,
            d_ff=64,
            num_encoder_layers=2,
            num_decoder_layers=2,
            relative_attention_num_buckets=8,
            relative_attention_max_distance=16,
        )

    @classmethod
    def preset(cls, name: str, **overrides) -> "T5Config":
        """A named FlanT5 size (flan-t5-small / -base / -large / -xl); fields may be overridden."""
        if name not in PRESETS:
            raise ValueError(f"unknown T5 preset {name!r}; known: {', '.join(PRESETS)}")
        return dataclasses.replace(PRESETS[name], **overrides)

    def create(self, rngs: nnx.Rngs) -> "T5":
        return T5(self, rngs=rngs)

    def inputs_spec(
        self, batch: int, enc_len: int, dec_len: int
    ) -> dict[str, jax.ShapeDtypeStruct]:
        """Shapes of one teacher-forced batch: encoder ids and mask, decoder inputs and targets."""
        i32, b = jnp.int32, jnp.bool_
        return {
            "input_ids": jax.ShapeDtypeStruct((batch, enc_len), i32),
            "input_mask": jax.ShapeDtypeStruct((batch, enc_len), b),
            "decoder_ids": jax.ShapeDtypeStruct((batch, dec_len), i32),
            "targets": jax.ShapeDtypeStruct((batch, dec_len), i32),
            "target_mask": jax.ShapeDtypeStruct((batch, dec_len), b),
        }

    def fake_inputs(self, rng: jax.Array, batch: int, enc_len: int, dec_len: int) -> dict:
        """Random inputs matching `inputs_spec`: right-padded, at least one real token per row,
        targets ending in EOS."""
        k_in, k_tg, k_len = jax.random.split(rng, 3)
        lens = jax.random.randint(
            k_len, (2, batch, 1), 1, jnp.array([[[enc_len]], [[dec_len]]]) + 1
        )
        input_mask = jnp.arange(enc_len) < lens[0]
        target_mask = jnp.arange(dec_len) < lens[1]
        first = max(self.pad_id, self.eos_id) + 1  # draw ordinary tokens, never pad / EOS
        input_ids = jax.random.randint(k_in, (batch, enc_len), first, self.vocab_size)
        targets = jax.random.randint(k_tg, (batch, dec_len), first, self.vocab_size)
        targets = jnp.where(jnp.arange(dec_len) == lens[1] - 1, self.eos_id, targets)
        targets = jnp.where(target_mask, targets, self.pad_id)
        return {
            "input_ids": jnp.where(input_mask, input_ids, self.pad_id),
            "input_mask": input_mask,
            "decoder_ids": shift_right(targets, self.decoder_start_id),
            "targets": targets,
            "target_mask": target_mask,
        }


PRESETS = {  # Hugging Face google/flan-t5-* config.json values
    "flan-t5-small": T5Config(),
    "flan-t5-base": T5Config(
        d_model=768, num_heads=12, d_ff=2048, num_encoder_layers=12, num_decoder_layers=12
    ),
    "flan-t5-large": T5Config(
        d_model=1024, num_heads=16, d_ff=2816, num_encoder_layers=24, num_decoder_layers=24
    ),
    "flan-t5-xl": T5Config(
        d_model=2048, num_heads=32, d_ff=5120, num_encoder_layers=24, num_decoder_layers=24
    ),
}


def _attention(cfg: T5Config, rngs: nnx.Rngs) -> Attention:
    return Attention(
        cfg.d_model,
        cfg.num_heads,
        cfg.d_kv,
        rngs=rngs,
        dtype=cfg.dtype,
        param_dtype=cfg.param_dtype,
    )


class EncoderBlock(nnx.Module):
    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        norm = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        self.attn_norm = RMSNorm(cfg.d_model, **norm)
        self.attn = _attention(cfg, rngs)
        self.mlp_norm = RMSNorm(cfg.d_model, **norm)
        self.mlp = GatedMLP(cfg.d_model, cfg.d_ff, dropout_rate=cfg.dropout_rate, rngs=rngs, **norm)
        self.dropout = nnx.Dropout(cfg.dropout_rate)

    def __call__(self, x, bias, mask, rngs):
        drop = dict(deterministic=rngs is None, rngs=rngs)
        h = self.attn_norm(x)
        x = x + self.dropout(self.attn(h, h, bias, mask), **drop)
        return x + self.dropout(self.mlp(self.mlp_norm(x), rngs=rngs), **drop)


class DecoderBlock(nnx.Module):
    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        norm = dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        self.self_norm = RMSNorm(cfg.d_model, **norm)
        self.self_attn = _attention(cfg, rngs)
        self.cross_norm = RMSNorm(cfg.d_model, **norm)
        self.cross_attn = _attention(cfg, rngs)
        self.mlp_norm = RMSNorm(cfg.d_model, **norm)
        self.mlp = GatedMLP(cfg.d_model, cfg.d_ff, dropout_rate=cfg.dropout_rate, rngs=rngs, **norm)
        self.dropout = nnx.Dropout(cfg.dropout_rate)

    def __call__(self, x, self_kv, self_bias, self_mask, cross_kv, cross_mask, rngs):
        """x: [B, T, D]; self_kv / cross_kv: (k, v) pairs [B, S, N, H] -> [B, T, D]."""
        drop = dict(deterministic=rngs is None, rngs=rngs)
        q = self.self_attn.query(self.self_norm(x))
        x = x + self.dropout(self.self_attn.out(q, *self_kv, self_bias, self_mask), **drop)
        q = self.cross_attn.query(self.cross_norm(x))
        x = x + self.dropout(self.cross_attn.out(q, *cross_kv, None, cross_mask), **drop)
        return x + self.dropout(self.mlp(self.mlp_norm(x), rngs=rngs), **drop)

    def step(self, x, t, cache_kv, w, self_bias, self_mask, cross_kv, cross_mask):
        """`__call__` at one position for KV-cached decoding (no dropout), on the block's
        `StepWeights` `w`. x: [B, 1, D]; cache_kv: (k [B, S, N, H], v [B, N, H, S]) ->
        (x [B, 1, D], (k, v) with position t written). cross_kv: (k [B, L, N, H],
        v [B, N, H, L]); self_bias [1, N, S]; self_mask [1, 1, S] and cross_mask [B, 1, L] bool."""
        batch, heads = x.shape[0], self.self_attn.num_heads
        q, k, v = jnp.split(_norm_times(self.self_norm, x, w.qkv), 3, axis=-1)
        k = jax.lax.dynamic_update_slice_in_dim(cache_kv[0], k.reshape(batch, 1, heads, -1), t, 1)
        v = jax.lax.dynamic_update_slice_in_dim(cache_kv[1], v.reshape(batch, heads, -1, 1), t, 3)
        ctx = _step_attend(q.reshape(batch, heads, -1), k, v, self_bias, self_mask)
        x = x + _times(ctx.reshape(batch, 1, -1), w.o)
        q = _norm_times(self.cross_norm, x, w.cross_q).reshape(batch, heads, -1)
        ctx = _step_attend(q, *cross_kv, None, cross_mask)
        x = x + _times(ctx.reshape(batch, 1, -1), w.cross_o)
        gate, up = jnp.split(_norm_times(self.mlp_norm, x, w.wi), 2, axis=-1)
        return x + _times(jax.nn.gelu(gate, approximate=True) * up, w.wo), (k, v)


def _times(x: jax.Array, w: jax.Array) -> jax.Array:
    """x [..., I] times a kernel stored transposed, w [O, I] -> [..., O]."""
    return jnp.einsum("...i,oi->...o", x, w)


def _norm_times(norm: RMSNorm, x: jax.Array, w: jax.Array) -> jax.Array:
    """`norm(x)` times a kernel w [O, I] that holds the norm's scale (`StepWeights`): x times w,
    then over the root mean square of x, so that the normalised x is never a kernel's output."""
    y = jnp.einsum("...i,oi->...o", x, w, preferred_element_type=jnp.float32)
    return (y * norm.inv_rms(x)).astype(norm.dtype)


def _step_attend(q, k, v, bias, mask) -> jax.Array:
    """`layers.attend` for one query position with the values' positions last (see
    `StepWeights`): q [B, N, H], k [B, S, N, H], v [B, N, H, S] -> [B, N, H]. The same float32
    logits, masking and softmax as `jax.nn.dot_product_attention`'s XLA path."""
    logits = jnp.einsum("bnh,bsnh->bns", q, k, preferred_element_type=jnp.float32)
    if bias is not None:
        logits = logits + bias.astype(jnp.float32)
    logits = jnp.where(mask, logits, -0.7 * jnp.finfo(jnp.float32).max)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    return jnp.einsum("bns,bnhs->bnh", probs, v)


class Stack(nnx.Module):
    """Blocks with one relative position bias (owned by layer 0 in HF, shared by all layers) and
    a final norm."""

    def __init__(self, cfg: T5Config, block: type, num_layers: int, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.bidirectional = block is EncoderBlock
        self.rel_bias = nnx.Embed(
            cfg.relative_attention_num_buckets,
            cfg.num_heads,
            param_dtype=cfg.param_dtype,
            embedding_init=normal_init(cfg.d_model**-0.5),
            rngs=rngs,
        )
        self.blocks = nnx.List([block(cfg, rngs=rngs) for _ in range(num_layers)])
        self.final_norm = RMSNorm(cfg.d_model, dtype=cfg.dtype, param_dtype=cfg.param_dtype)
        self.dropout = nnx.Dropout(cfg.dropout_rate)

    def position_bias(self, q_pos: jax.Array, k_pos: jax.Array) -> jax.Array:
        """q_pos: [T], k_pos: [S] int positions -> float32 bias [1, N, T, S]."""
        buckets = relative_position_bucket(
            k_pos[None, :] - q_pos[:, None],
            bidirectional=self.bidirectional,
            num_buckets=self.cfg.relative_attention_num_buckets,
            max_distance=self.cfg.relative_attention_max_distance,
        )
        return jnp.transpose(self.rel_bias.embedding[...][buckets], (2, 0, 1))[None]


def shift_right(targets: jax.Array, start_id: int) -> jax.Array:
    """Teacher-forcing decoder inputs: targets [B, T] -> [start, targets[:, :-1]] [B, T]."""
    start = jnp.full((*targets.shape[:-1], 1), start_id, targets.dtype)
    return jnp.concatenate([start, targets[..., :-1]], axis=-1)


class StepWeights(NamedTuple):
    """A decoder block's kernels as the cached step reads them, made once per generate call
    (`T5.init_cache`): in the compute dtype, each transposed to [out, in], and the q, k, v
    kernels side by side, as are wi_0 and wi_1. The kernels after a norm (qkv, cross_q, wi) hold
    its scale, so the step multiplies the raw residual and divides by its RMS afterwards.

    At batch 1 XLA turns each product into a reduction over the input axis. With that axis last
    in memory it is one kernel; the [in, out] layout gave two, with a product as large as the
    kernel written and read back, and the normalised input was a kernel of its own. The
    parameters keep the HF layout, for the converter."""

    qkv: jax.Array  # [3 N H, D]
    o: jax.Array  # [D, N H]
    cross_q: jax.Array  # [N H, D]
    cross_o: jax.Array  # [D, N H]
    wi: jax.Array  # [2 d_ff, D]: wi_0 then wi_1
    wo: jax.Array  # [D, d_ff]


class KVCache(NamedTuple):
    """Decoder state for generation. Self-attention K/V are preallocated to the static max length
    and filled one position per step; cross-attention K/V are computed once from the encoder.
    Values keep their positions last, so that the step's attention, like its products, reduces
    over the last axis (`StepWeights`)."""

    self_k: tuple[jax.Array, ...]  # per decoder layer [B, S_max, N, H]
    self_v: tuple[jax.Array, ...]  # per decoder layer [B, N, H, S_max]
    cross_k: tuple[jax.Array, ...]  # per decoder layer [B, L, N, H]
    cross_v: tuple[jax.Array, ...]  # per decoder layer [B, N, H, L]
    enc_mask: jax.Array  # [B, L] bool
    weights: tuple[StepWeights, ...]  # per decoder layer

    def select(self, rows: jax.Array) -> "KVCache":
        """Reorder the self-attention rows (beam search). rows: [B] int indices into the batch,
        each pointing at a row with the same encoder input (cross K/V are kept as they are)."""
        return self._replace(
            self_k=tuple(k[rows] for k in self.self_k), self_v=tuple(v[rows] for v in self.self_v)
        )


class T5(nnx.Module):
    """T5 v1.1 encoder-decoder with untied input embedding (`shared`) and `lm_head`."""

    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.shared = nnx.Embed(
            cfg.vocab_size,
            cfg.d_model,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
            embedding_init=normal_init(1.0),
            rngs=rngs,
        )
        self.encoder = Stack(cfg, EncoderBlock, cfg.num_encoder_layers, rngs=rngs)
        self.decoder = Stack(cfg, DecoderBlock, cfg.num_decoder_layers, rngs=rngs)
        # Fan-in scaled as in t5x (variance_scaling(1, "fan_in")), so initial logits have unit
        # scale; HF's std 1.0 gives logits of std sqrt(d_model) and initial losses near 70.
        self.lm_head = Dense(
            cfg.d_model,
            cfg.vocab_size,
            std=cfg.d_model**-0.5,
            rngs=rngs,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
        )

    def embed(self, ids: jax.Array) -> jax.Array:
        """ids: [B, L] int -> [B, L, D] in the compute dtype (T5 does not scale embeddings)."""
        if not self.cfg.one_hot_embed:
            return self.shared(ids)
        dtype = self.cfg.dtype
        one_hot = jax.nn.one_hot(ids, self.cfg.vocab_size, dtype=dtype)
        table = self.shared.embedding[...].astype(dtype)
        # HIGHEST: a float32 product must not round the table (TF32 on some GPUs).
        return jnp.matmul(one_hot, table, precision=jax.lax.Precision.HIGHEST)

    def encode(self, embeds: jax.Array, mask: jax.Array, *, rngs: nnx.Rngs | None = None):
        """embeds: [B, L, D], mask: [B, L] bool (True = real token) -> [B, L, D]."""
        _check(embeds, 3, "embeds", self.cfg.d_model)
        _check_mask(mask, embeds.shape[:2], "mask")
        enc = self.encoder
        drop = dict(deterministic=rngs is None, rngs=rngs)
        x = enc.dropout(embeds.astype(self.cfg.dtype), **drop)
        pos = jnp.arange(x.shape[1])
        bias, key_mask = enc.position_bias(pos, pos), mask[:, None, None, :]
        for block in enc.blocks:
            x = block(x, bias, key_mask, rngs)
        return enc.dropout(enc.final_norm(x), **drop)

    def decode_hidden(self, decoder_ids, enc_out, enc_mask, *, rngs: nnx.Rngs | None = None):
        """Teacher-forced, causal decoder: decoder_ids [B, T], enc_out [B, L, D], enc_mask [B, L]
        -> final hidden states [B, T, D] (after the final norm, before `lm_head`)."""
        _check(enc_out, 3, "enc_out", self.cfg.d_model)
        _check_mask(enc_mask, enc_out.shape[:2], "enc_mask")
        if decoder_ids.ndim != 2 or decoder_ids.shape[0] != enc_out.shape[0]:
            raise ValueError(
                f"decoder_ids must be [B={enc_out.shape[0]}, T], got {decoder_ids.shape}"
            )
        dec = self.decoder
        drop = dict(deterministic=rngs is None, rngs=rngs)
        x = dec.dropout(self.embed(decoder_ids), **drop)
        pos = jnp.arange(x.shape[1])
        bias, causal = dec.position_bias(pos, pos), (pos[:, None] >= pos[None, :])[None, None]
        cross_mask = enc_mask[:, None, None, :]
        for block in dec.blocks:
            h = block.self_norm(x)  # keys/values of the whole sequence, masked causally
            self_kv = block.self_attn.keys_values(h)
            cross_kv = block.cross_attn.keys_values(enc_out.astype(self.cfg.dtype))
            x = block(x, self_kv, bias, causal, cross_kv, cross_mask, rngs)
        return dec.dropout(dec.final_norm(x), **drop)

    def logits(self, hidden: jax.Array) -> jax.Array:
        """hidden: [..., D] -> logits [..., V] (untied head: no d_model**-0.5 rescale)."""
        return self.lm_head(hidden)

    def decode(self, decoder_ids, enc_out, enc_mask, *, rngs: nnx.Rngs | None = None):
        """decoder_ids [B, T], enc_out [B, L, D], enc_mask [B, L] -> logits [B, T, V]."""
        return self.logits(self.decode_hidden(decoder_ids, enc_out, enc_mask, rngs=rngs))

    def __call__(self, input_ids, input_mask, decoder_ids, *, rngs: nnx.Rngs | None = None):
        """Plain text-to-text forward: ids [B, L], mask [B, L], decoder ids [B, T] -> [B, T, V]."""
        enc_out = self.encode(self.embed(input_ids), input_mask, rngs=rngs)
        return self.decode(decoder_ids, enc_out, input_mask, rngs=rngs)

    def init_cache(self, enc_out: jax.Array, enc_mask: jax.Array, max_len: int) -> KVCache:
        """Precompute cross-attention K/V once and allocate self-attention K/V for `max_len`
        decoder positions. enc_out: [B, L, D], enc_mask: [B, L] bool."""
        _check(enc_out, 3, "enc_out", self.cfg.d_model)
        _check_mask(enc_mask, enc_out.shape[:2], "enc_mask")
        if not isinstance(max_len, int) or max_len < 1:
            raise ValueError(f"max_len must be a positive (static) int, got {max_len!r}")
        cfg, batch = self.cfg, enc_out.shape[0]
        keys = jnp.zeros((batch, max_len, cfg.num_heads, cfg.d_kv), cfg.dtype)
        values = jnp.zeros((batch, cfg.num_heads, cfg.d_kv, max_len), cfg.dtype)
        cross = [b.cross_attn.keys_values(enc_out.astype(cfg.dtype)) for b in self.decoder.blocks]
        n = len(cross)
        return KVCache(
            (keys,) * n,
            (values,) * n,
            tuple(k for k, _ in cross),
            tuple(_row_major(jnp.transpose(v, (0, 2, 3, 1))) for _, v in cross),
            enc_mask,
            tuple(_step_weights(b, cfg.dtype) for b in self.decoder.blocks),
        )

    def decode_step(
        self, ids: jax.Array, t: jax.Array, cache: KVCache
    ) -> tuple[jax.Array, KVCache]:
        """One incremental decoder step at position `t` (int scalar, may be traced).

        ids: [B] the token at position t (the start id at t = 0); t < the cache's max_len.
        Returns logits [B, V] for the next token and the cache with position t written in.
        """
        dec, max_len = self.decoder, cache.self_k[0].shape[1]
        t = jnp.asarray(t, jnp.int32)
        # A row of the table, not `embed`: the one-hot product is for the training gradient.
        x = self.shared.embedding[...][ids[:, None]].astype(self.cfg.dtype)  # [B, 1, D]
        k_pos = jnp.arange(max_len)
        bias = dec.position_bias(t[None], k_pos)[:, :, 0]  # [1, N, S_max]
        self_mask = (k_pos <= t)[None, None, :]
        cross_mask = cache.enc_mask[:, None, :]
        new_k, new_v = [], []
        for i, block in enumerate(dec.blocks):
            cross_kv = (cache.cross_k[i], cache.cross_v[i])
            x, (k, v) = block.step(
                x, t, (cache.self_k[i], cache.self_v[i]), cache.weights[i], bias, self_mask,
                cross_kv, cross_mask,
            )  # fmt: skip
            new_k.append(k)
            new_v.append(v)
        logits = self.logits(dec.final_norm(x))[:, 0]
        return logits, cache._replace(self_k=tuple(new_k), self_v=tuple(new_v))


_PORTABLE = contextvars.ContextVar("t5_portable_layouts", default=False)


@contextlib.contextmanager
def portable_layouts():
    """Within it, the programs traced leave every memory layout to XLA (no layout constraint):
    for `jax.export`, which does not serialise layout constraints (no compatibility guarantee).
    An exported decode step therefore runs without the row-major kernels of `StepWeights`."""
    token = _PORTABLE.set(True)
    try:
        yield
    finally:
        _PORTABLE.reset(token)


def _row_major(x: jax.Array) -> jax.Array:
    """x laid out row-major in memory where the program is compiled for a GPU: XLA would
    otherwise give a transposed array the layout of its source (no copy), which turns the step's
    reductions back into column ones. Elsewhere, and under `portable_layouts`, x as it is."""
    if _PORTABLE.get():
        return x
    row_major = Layout(tuple(range(x.ndim)))
    return jax.lax.platform_dependent(
        x,
        cuda=lambda y: with_layout_constraint(y, row_major),
        rocm=lambda y: with_layout_constraint(y, row_major),
        default=lambda y: y,
    )


def _step_weights(block: DecoderBlock, dtype: str) -> StepWeights:
    """A decoder block's `StepWeights`."""
    attn, cross, mlp = block.self_attn, block.cross_attn, block.mlp

    def stacked(*dense: Dense, norm: RMSNorm | None = None) -> jax.Array:
        """[out, in], side by side along out; times the norm's scale along in."""
        w = jnp.concatenate([d.kernel[...].T for d in dense], axis=0)
        if norm is not None:
            w = w * norm.scale[...]
        return _row_major(w.astype(dtype))

    return StepWeights(
        qkv=stacked(attn.q, attn.k, attn.v, norm=block.self_norm),
        o=stacked(attn.o),
        cross_q=stacked(cross.q, norm=block.cross_norm),
        cross_o=stacked(cross.o),
        wi=stacked(mlp.wi_0, mlp.wi_1, norm=block.mlp_norm),
        wo=stacked(mlp.wo),
    )


def _check(x: jax.Array, ndim: int, name: str, last: int) -> None:
    if x.ndim != ndim or x.shape[-1] != last:
        raise ValueError(f"{name} must have shape [B, L, {last}], got {x.shape}")


def _check_mask(mask: jax.Array, shape: tuple[int, ...], name: str) -> None:
    if mask.shape != tuple(shape) or mask.dtype != jnp.bool_:
        raise ValueError(
            f"{name} must be bool [B, L] = {tuple(shape)}, got {mask.dtype} {mask.shape}"
        )


def loss(logits: jax.Array, targets: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Token cross-entropy and accuracy in float32, averaged over tokens where `mask` is True.

    logits: [B, T, V], targets: [B, T] int, mask: [B, T] bool. Returns (loss, accuracy) scalars;
    both are 0 for a batch with no target tokens.
    """
    if logits.shape[:-1] != targets.shape or targets.shape != mask.shape:
        raise ValueError(
            f"logits [B, T, V], targets [B, T], mask [B, T] disagree: "
            f"{logits.shape}, {targets.shape}, {mask.shape}"
        )
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]
    weight = mask.astype(jnp.float32)
    count = jnp.maximum(weight.sum(), 1.0)
    correct = (jnp.argmax(logits, axis=-1) == targets).astype(jnp.float32)
    return (nll * weight).sum() / count, (correct * weight).sum() / count


def num_params(tree) -> int:
    """Total number of parameter entries in a pytree of arrays or shapes."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))
