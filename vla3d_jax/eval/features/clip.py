"""CLIP image and text towers (OpenAI ViT-B/32 layout) for CLIP similarity of goal images.

Images [B, H, W, 3] in [0, 1] are resized so the shorter side is `image_size` (bicubic,
antialiased like PIL's; OpenAI resizes uint8 PIL images, so values differ slightly), centre
cropped, and normalised with CLIP's channel mean / std. Texts are token ids [B, L] (L <= 77) from
the CLIP BPE tokenizer, which is not shipped here; the text feature is read at the end-of-text
token, found as the largest id in each row (as OpenAI's code does: EOT is the last vocabulary id).

Weights: a safetensors file with either naming, detected from the keys:
- OpenAI CLIP (`clip.load(...)[0].state_dict()` saved with `safetensors.torch.save_file`):
  `visual.conv1.weight`, `visual.transformer.resblocks.0.attn.in_proj_weight`, `text_projection`..
- Hugging Face `CLIPModel` (`openai/clip-vit-base-patch32`'s `model.safetensors`):
  `vision_model.encoder.layers.0.self_attn.q_proj.weight`, `visual_projection.weight`, ...
"""

import dataclasses
import os
import re
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax.typing import ArrayLike

from vla3d_jax.eval.features import (
    NO_WEIGHTS,
    FeatureMetric,
    WeightsError,
    batched,
    derived_layout,
    host_init,
    load_layout,
    pure_apply,
    read_safetensors,
)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


@dataclasses.dataclass(frozen=True)
class CLIPConfig:
    """CLIP's two towers. The defaults are ViT-B/32 (151,277,313 parameters)."""

    image_size: int = 224  # input resolution of the image tower
    patch_size: int = 32
    vision_width: int = 768
    vision_layers: int = 12
    vision_heads: int = 12
    embed_dim: int = 512  # the joint image-text embedding
    context_length: int = 77  # most text tokens
    vocab_size: int = 49408
    text_width: int = 512
    text_layers: int = 12
    text_heads: int = 8
    dtype: str = "float32"  # compute dtype; parameters, norms and softmax stay float32

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of {self.patch_size}")
        for width, heads in (
            (self.vision_width, self.vision_heads),
            (self.text_width, self.text_heads),
        ):
            if width % heads:
                raise ValueError(f"width {width} does not split into {heads} heads")
        jnp.dtype(self.dtype)

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    def create(self, rngs: nnx.Rngs) -> "CLIP":
        """Random weights (for tests); real use loads them with `load`."""
        return host_init(lambda: CLIP(self, rngs=nnx.Rngs(0)), rngs)

    def inputs_spec(self, batch: int) -> tuple[jax.ShapeDtypeStruct, jax.ShapeDtypeStruct]:
        """(images [B, S, S, 3] float32 in [0, 1], tokens [B, context_length] int32)."""
        size = self.image_size
        return (
            jax.ShapeDtypeStruct((batch, size, size, 3), jnp.float32),
            jax.ShapeDtypeStruct((batch, self.context_length), jnp.int32),
        )

    def fake_inputs(self, batch: int, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        images, tokens = self.inputs_spec(batch)
        k1, k2 = jax.random.split(rng)
        ids = jax.random.randint(k2, tokens.shape, 1, self.vocab_size - 1)
        eot = jnp.arange(batch) % (self.context_length - 1) + 1  # one EOT per row, then zeros
        ids = jnp.where(jnp.arange(self.context_length) < eot[:, None], ids, 0)
        ids = ids.at[jnp.arange(batch), eot].set(self.vocab_size - 1)
        return jax.random.uniform(k1, images.shape), ids


class Attention(nnx.Module):
    """Multi-head self-attention with torch's stacked q / k / v input projection."""

    def __init__(self, width: int, heads: int, dtype, *, rngs: nnx.Rngs):
        self.heads, self.dtype = heads, dtype
        self.in_proj = nnx.Linear(width, 3 * width, dtype=dtype, rngs=rngs)
        self.out_proj = nnx.Linear(width, width, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, causal: bool) -> jax.Array:
        """x: [B, L, D] -> [B, L, D]; softmax in float32."""
        b, length, width = x.shape
        qkv = self.in_proj(x.astype(self.dtype)).reshape(b, length, 3, self.heads, -1)
        q, k, v = jnp.moveaxis(qkv, 2, 0)
        logits = jnp.einsum("bqhd,bkhd->bhqk", q, k).astype(jnp.float32) / np.sqrt(q.shape[-1])
        if causal:
            logits = jnp.where(jnp.tri(length, dtype=bool), logits, -jnp.inf)
        weights = jax.nn.softmax(logits, axis=-1).astype(self.dtype)
        return self.out_proj(jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, length, width))


class MLP(nnx.Module):
    """Linear (4x width), QuickGELU (what the OpenAI weights were trained with), linear."""

    def __init__(self, width: int, dtype, *, rngs: nnx.Rngs):
        self.dtype = dtype
        self.c_fc = nnx.Linear(width, 4 * width, dtype=dtype, rngs=rngs)
        self.c_proj = nnx.Linear(4 * width, width, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        h = self.c_fc(x.astype(self.dtype))
        return self.c_proj(h * jax.nn.sigmoid(1.702 * h))


class Block(nnx.Module):
    """Pre-norm residual block; the residual stream stays float32."""

    def __init__(self, width: int, heads: int, dtype, *, rngs: nnx.Rngs):
        norm = dict(epsilon=1e-5, dtype=jnp.float32, rngs=rngs)
        self.ln_1, self.ln_2 = nnx.LayerNorm(width, **norm), nnx.LayerNorm(width, **norm)
        self.attn = Attention(width, heads, dtype, rngs=rngs)
        self.mlp = MLP(width, dtype, rngs=rngs)

    def __call__(self, x: jax.Array, causal: bool) -> jax.Array:
        """x: [B, L, D] float32 -> [B, L, D]."""
        x = x + self.attn(self.ln_1(x), causal).astype(jnp.float32)
        return x + self.mlp(self.ln_2(x)).astype(jnp.float32)


class Transformer(nnx.Module):
    def __init__(self, width: int, layers: int, heads: int, dtype, *, rngs: nnx.Rngs):
        self.resblocks = nnx.List([Block(width, heads, dtype, rngs=rngs) for _ in range(layers)])

    def __call__(self, x: jax.Array, causal: bool = False) -> jax.Array:
        for block in self.resblocks:
            x = block(x, causal)
        return x


class VisionTransformer(nnx.Module):
    def __init__(self, cfg: CLIPConfig, *, rngs: nnx.Rngs):
        w, dtype = cfg.vision_width, jnp.dtype(cfg.dtype)
        p = cfg.patch_size
        self.conv1 = nnx.Conv(
            3, w, (p, p), p, padding="VALID", use_bias=False, dtype=dtype, rngs=rngs
        )
        self.class_embedding = nnx.Param(jnp.zeros((w,)))
        self.positional_embedding = nnx.Param(jnp.zeros((cfg.grid**2 + 1, w)))
        self.ln_pre = nnx.LayerNorm(w, epsilon=1e-5, rngs=rngs)
        self.transformer = Transformer(w, cfg.vision_layers, cfg.vision_heads, dtype, rngs=rngs)
        self.ln_post = nnx.LayerNorm(w, epsilon=1e-5, rngs=rngs)
        self.proj = nnx.Param(jnp.zeros((w, cfg.embed_dim)))

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: normalised [B, S, S, 3] -> [B, embed_dim]."""
        x = self.conv1(x)
        x = x.reshape(x.shape[0], -1, x.shape[-1]).astype(jnp.float32)  # [B, grid^2, W]
        cls = jnp.broadcast_to(self.class_embedding[...], (x.shape[0], 1, x.shape[-1]))
        x = jnp.concatenate([cls, x], axis=1) + self.positional_embedding[...]
        x = self.transformer(self.ln_pre(x))
        return jnp.einsum("bw,we->be", self.ln_post(x[:, 0]), self.proj[...])


class CLIP(nnx.Module):
    """`encode_image(images)` and `encode_text(tokens)` -> unnormalised [B, embed_dim] float32."""

    def __init__(self, cfg: CLIPConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        w, dtype = cfg.text_width, jnp.dtype(cfg.dtype)
        self.visual = VisionTransformer(cfg, rngs=rngs)
        self.token_embedding = nnx.Embed(cfg.vocab_size, w, rngs=rngs)
        self.positional_embedding = nnx.Param(jnp.zeros((cfg.context_length, w)))
        self.transformer = Transformer(w, cfg.text_layers, cfg.text_heads, dtype, rngs=rngs)
        self.ln_final = nnx.LayerNorm(w, epsilon=1e-5, rngs=rngs)
        self.text_projection = nnx.Param(jnp.zeros((w, cfg.embed_dim)))
        self.logit_scale = nnx.Param(jnp.zeros(()))

    def preprocess(self, images: jax.Array) -> jax.Array:
        """images [B, H, W, 3] in [0, 1] -> resized, centre-cropped, normalised [B, S, S, 3]."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B, H, W, 3], got shape {images.shape}")
        b, h, w, _ = images.shape
        size = self.cfg.image_size
        scale = size / min(h, w)
        rh, rw = max(size, round(h * scale)), max(size, round(w * scale))
        x = images.astype(jnp.float32)
        if (rh, rw) != (h, w):
            x = jax.image.resize(x, (b, rh, rw, 3), "bicubic")
        top, left = (rh - size) // 2, (rw - size) // 2
        x = x[:, top : top + size, left : left + size]
        return (x - jnp.asarray(CLIP_MEAN)) / jnp.asarray(CLIP_STD)

    def encode_image(self, images: jax.Array) -> jax.Array:
        """images: [B, H, W, 3] in [0, 1] -> [B, embed_dim]."""
        return self.visual(self.preprocess(images).astype(jnp.dtype(self.cfg.dtype)))

    def encode_text(self, tokens: jax.Array) -> jax.Array:
        """tokens: [B, L] int ids, L <= context_length, one EOT (the largest id) per row."""
        if tokens.ndim != 2 or tokens.shape[1] > self.cfg.context_length:
            raise ValueError(
                f"tokens must be [B, L] with L <= {self.cfg.context_length}, got {tokens.shape}"
            )
        length = tokens.shape[1]
        x = self.token_embedding(tokens).astype(jnp.float32)
        x = self.transformer(x + self.positional_embedding[:length], causal=True)
        x = self.ln_final(x)[jnp.arange(x.shape[0]), jnp.argmax(tokens, axis=-1)]
        return jnp.einsum("bw,we->be", x, self.text_projection[...])


def layout(model: CLIP) -> dict[str, tuple[tuple[Any, ...], str]]:
    """OpenAI torch name -> (our variable path, transform) for every variable."""
    rename = {
        "attn.in_proj.weight": "attn.in_proj_weight",
        "attn.in_proj.bias": "attn.in_proj_bias",
    }
    return derived_layout(model, rename=rename)


_HF_BLOCK = {
    "layer_norm1": "ln_1",
    "layer_norm2": "ln_2",
    "mlp.fc1": "mlp.c_fc",
    "mlp.fc2": "mlp.c_proj",
    "self_attn.out_proj": "attn.out_proj",
}
_HF_TOP = {
    "vision_model.embeddings.patch_embedding.weight": "visual.conv1.weight",
    "vision_model.embeddings.class_embedding": "visual.class_embedding",
    "vision_model.embeddings.position_embedding.weight": "visual.positional_embedding",
    "vision_model.pre_layrnorm.weight": "visual.ln_pre.weight",  # sic: HF's spelling
    "vision_model.pre_layrnorm.bias": "visual.ln_pre.bias",
    "vision_model.post_layernorm.weight": "visual.ln_post.weight",
    "vision_model.post_layernorm.bias": "visual.ln_post.bias",
    "text_model.embeddings.token_embedding.weight": "token_embedding.weight",
    "text_model.embeddings.position_embedding.weight": "positional_embedding",
    "text_model.final_layer_norm.weight": "ln_final.weight",
    "text_model.final_layer_norm.bias": "ln_final.bias",
    "logit_scale": "logit_scale",
}
_HF_LAYER_RE = re.compile(r"^(vision|text)_model\.encoder\.layers\.(\d+)\.(.+)\.(weight|bias)$")


def hf_to_openai(tensors: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rename Hugging Face `CLIPModel` tensors to OpenAI's (q / k / v stacked into in_proj)."""
    out, qkv = {}, {}
    for name, value in tensors.items():
        if name.endswith("position_ids"):
            continue  # a buffer, not a weight
        if name in _HF_TOP:
            out[_HF_TOP[name]] = value
        elif name in ("visual_projection.weight", "text_projection.weight"):
            out["visual.proj" if name.startswith("visual") else "text_projection"] = value.T
        elif match := _HF_LAYER_RE.match(name):
            tower, layer, module, leaf = match.groups()
            prefix = f"{'visual.' if tower == 'vision' else ''}transformer.resblocks.{layer}"
            if module in ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj"):
                qkv.setdefault((prefix, leaf), {})[module[-6]] = value
            elif module in _HF_BLOCK:
                out[f"{prefix}.{_HF_BLOCK[module]}.{leaf}"] = value
            else:
                out[name] = value  # left as is: reported as unexpected
        else:
            out[name] = value
    for (prefix, leaf), parts in qkv.items():
        if set(parts) != {"q", "k", "v"}:
            raise WeightsError(f"{prefix}: q/k/v projections incomplete, have {sorted(parts)}")
        out[f"{prefix}.attn.in_proj_{leaf}"] = np.concatenate([parts[c] for c in "qkv"])
    return out


def _ignored(name: str) -> bool:
    return name in ("input_resolution", "context_length", "vocab_size")  # OpenAI JIT extras


def load(weights_path: str | os.PathLike, cfg: CLIPConfig | None = None) -> CLIP:
    """CLIP with weights from a safetensors file in OpenAI or Hugging Face naming."""
    cfg = cfg or CLIPConfig()
    tensors = read_safetensors(weights_path)
    if any(k.startswith(("vision_model.", "text_model.")) for k in tensors):
        tensors = hf_to_openai(tensors)
    model = nnx.eval_shape(lambda: CLIP(cfg, rngs=nnx.Rngs(0)))
    load_layout(model, layout(model), tensors, f"CLIP weights {str(weights_path)!r}", _ignored)
    return model


def _normalised(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def clip_similarity(
    images: ArrayLike,
    others: ArrayLike,
    weights_path: str | os.PathLike | None,
    cfg: CLIPConfig | None = None,
    batch_size: int = 64,
) -> FeatureMetric:
    """Mean cosine similarity (in [-1, 1]) of CLIP embeddings over N pairs.

    images: [N, H, W, 3] in [0, 1]; others: paired images of that form, or int token ids [N, L].
    """
    if weights_path is None:
        return FeatureMetric("CLIP similarity", None, f"{NO_WEIGHTS} (a CLIP safetensors file)")
    images, others = np.asarray(images), np.asarray(others)
    if len(images) != len(others) or not len(images):
        raise ValueError(f"need N >= 1 pairs, got {len(images)} images and {len(others)} others")
    model = load(weights_path, cfg)
    encode_image, state = pure_apply(model, "encode_image")
    a = batched(lambda x: encode_image(state, x), images, batch_size)
    if np.issubdtype(others.dtype, np.integer):
        encode_text, state = pure_apply(model, "encode_text")
        b = batched(lambda x: encode_text(state, x), others, batch_size)
    else:
        b = batched(lambda x: encode_image(state, x), others, batch_size)
    value = float(np.mean(np.sum(_normalised(a) * _normalised(b), axis=-1)))
    return FeatureMetric("CLIP similarity", value, None, (len(a), len(b)))
