"""Layers shared by the RGB-D autoencoder and the latent UNet, in the diffusers layout.

Attribute names follow the module names of diffusers (`resnets`, `conv1`, `to_q`, `ff`, ...), so
the converters in `vla3d_jax.models.convert` map checkpoint tensors to parameters by name, and a
LoRA wrapper can select the attention and projection layers by path. Images are NHWC. Every
weight is an `nnx.Conv` / `nnx.Linear` with float32 parameters computing in `dtype`.
"""

import jax
import jax.numpy as jnp
from flax import nnx


def check_groups(owner: str, widths: tuple[int, ...], groups: int) -> None:
    """Raise a ValueError naming `owner` unless `groups` divides every width."""
    bad = [w for w in widths if w % groups]
    if groups < 1 or bad:
        raise ValueError(f"{owner}.norm_groups={groups} must divide every width, not {bad}")


def group_norm(channels: int, groups: int, eps: float, dtype, rngs: nnx.Rngs) -> nnx.GroupNorm:
    """GroupNorm over (H, W, channels-of-the-group), as torch.nn.GroupNorm with affine=True."""
    return nnx.GroupNorm(channels, num_groups=groups, epsilon=eps, dtype=dtype, rngs=rngs)


def conv(cin: int, cout: int, kernel: int, dtype, rngs: nnx.Rngs, stride: int = 1, pad=None):
    """A 2D convolution with torch-style explicit padding (kernel // 2 on each side by default)."""
    pad = kernel // 2 if pad is None else pad
    pads = [pad, pad] if isinstance(pad, tuple) else [(pad, pad), (pad, pad)]
    return nnx.Conv(cin, cout, (kernel, kernel), stride, padding=pads, dtype=dtype, rngs=rngs)


class ResnetBlock(nnx.Module):
    """GroupNorm -> SiLU -> conv3x3 (+ projected time embedding) -> GroupNorm -> SiLU -> conv3x3,
    added to the input (through a 1x1 `conv_shortcut` when the width changes).

    x: [B, H, W, Cin], temb: [B, T] or None -> [B, H, W, Cout].
    """

    def __init__(self, cin, cout, *, groups, eps, dtype, rngs, temb_dim: int | None = None):
        self.norm1 = group_norm(cin, groups, eps, dtype, rngs)
        self.conv1 = conv(cin, cout, 3, dtype, rngs)
        self.time_emb_proj = (
            None if temb_dim is None else nnx.Linear(temb_dim, cout, dtype=dtype, rngs=rngs)
        )
        self.norm2 = group_norm(cout, groups, eps, dtype, rngs)
        self.conv2 = conv(cout, cout, 3, dtype, rngs)
        self.conv_shortcut = conv(cin, cout, 1, dtype, rngs) if cin != cout else None

    def __call__(self, x: jax.Array, temb: jax.Array | None = None) -> jax.Array:
        h = self.conv1(jax.nn.silu(self.norm1(x)))
        if self.time_emb_proj is not None:
            h = h + self.time_emb_proj(jax.nn.silu(temb))[:, None, None, :]
        h = self.conv2(jax.nn.silu(self.norm2(h)))
        skip = x if self.conv_shortcut is None else self.conv_shortcut(x)
        return skip + h


class Downsample(nnx.Module):
    """Stride-2 conv3x3: [B, H, W, C] -> [B, H/2, W/2, C].

    diffusers pads the autoencoder's down-sampling asymmetrically (one row / column at the bottom
    / right, `pad=(0, 1)`) and the UNet's symmetrically (`pad=1`); weights are only right with the
    padding they were trained with.
    """

    def __init__(self, channels: int, *, pad, dtype, rngs: nnx.Rngs):
        self.conv = conv(channels, channels, 3, dtype, rngs, stride=2, pad=pad)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.conv(x)


class Upsample(nnx.Module):
    """Nearest-neighbour 2x up-sampling, then conv3x3: [B, H, W, C] -> [B, 2H, 2W, C]."""

    def __init__(self, channels: int, *, dtype, rngs: nnx.Rngs):
        self.conv = conv(channels, channels, 3, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
        return self.conv(x)


def attend(q, k, v, heads: int, mask: jax.Array | None = None) -> jax.Array:
    """Multi-head scaled dot-product attention through `jax.nn.dot_product_attention`.

    q: [B, T, D], k / v: [B, S, D], mask: [B, S] bool key mask or None -> [B, T, D]. A query row
    whose keys are all masked attends to every key uniformly (XLA's convention); callers keep at
    least one valid key per row.
    """
    b, t, d = q.shape
    if d % heads:
        raise ValueError(f"attention width {d} is not divisible by {heads} heads")
    split = lambda x: x.reshape(x.shape[0], x.shape[1], heads, d // heads)  # noqa: E731
    mask = None if mask is None else mask[:, None, None, :]  # [B, N, T, S] by broadcasting
    out = jax.nn.dot_product_attention(split(q), split(k), split(v), mask=mask)
    return out.reshape(b, t, d)


class Attention(nnx.Module):
    """diffusers' `Attention`: `to_q` / `to_k` / `to_v` / `to_out` projections around
    multi-head attention. Self-attention when `context` is None.

    x: [B, T, D], context: [B, S, Dc] or None, mask: [B, S] bool or None -> [B, T, D].
    """

    def __init__(self, dim, context_dim, heads, *, qkv_bias: bool, dtype, rngs: nnx.Rngs):
        self.heads = heads
        self.to_q = nnx.Linear(dim, dim, use_bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.to_k = nnx.Linear(context_dim, dim, use_bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.to_v = nnx.Linear(context_dim, dim, use_bias=qkv_bias, dtype=dtype, rngs=rngs)
        self.to_out = nnx.Linear(dim, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x, context=None, mask=None) -> jax.Array:
        context = x if context is None else context
        out = attend(self.to_q(x), self.to_k(context), self.to_v(context), self.heads, mask)
        return self.to_out(out)


class SpatialSelfAttention(Attention):
    """The autoencoder's mid-block attention: GroupNorm, one head over all H*W positions, and a
    residual connection. x: [B, H, W, C] -> [B, H, W, C]."""

    def __init__(self, channels: int, *, groups: int, eps: float, dtype, rngs: nnx.Rngs):
        super().__init__(channels, channels, 1, qkv_bias=True, dtype=dtype, rngs=rngs)
        self.group_norm = group_norm(channels, groups, eps, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        b, h, w, c = x.shape
        tokens = self.group_norm(x).reshape(b, h * w, c)
        return x + super().__call__(tokens).reshape(b, h, w, c)


class FeedForward(nnx.Module):
    """GEGLU feed-forward: `proj` to 2 x (mult * D), value * gelu(gate), `out` back to D.
    x: [B, T, D] -> [B, T, D]. diffusers calls the layers `ff.net.0.proj` and `ff.net.2`."""

    def __init__(self, dim: int, *, mult: int = 4, dtype, rngs: nnx.Rngs):
        self.proj = nnx.Linear(dim, 2 * mult * dim, dtype=dtype, rngs=rngs)
        self.out = nnx.Linear(mult * dim, dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        value, gate = jnp.split(self.proj(x), 2, axis=-1)
        return self.out(value * jax.nn.gelu(gate, approximate=False))


class TransformerBlock(nnx.Module):
    """Pre-LayerNorm self-attention, cross-attention to the conditioning, GEGLU feed-forward.

    x: [B, T, D], cond: [B, S, Dc], mask: [B, S] bool -> [B, T, D].
    """

    def __init__(self, dim: int, cond_dim: int, heads: int, *, dtype, rngs: nnx.Rngs):
        norm = lambda: nnx.LayerNorm(dim, epsilon=1e-5, dtype=dtype, rngs=rngs)  # noqa: E731
        self.norm1 = norm()
        self.attn1 = Attention(dim, dim, heads, qkv_bias=False, dtype=dtype, rngs=rngs)
        self.norm2 = norm()
        self.attn2 = Attention(dim, cond_dim, heads, qkv_bias=False, dtype=dtype, rngs=rngs)
        self.norm3 = norm()
        self.ff = FeedForward(dim, dtype=dtype, rngs=rngs)

    def __call__(self, x, cond, mask) -> jax.Array:
        x = x + self.attn1(self.norm1(x))
        x = x + self.attn2(self.norm2(x), cond, mask)
        return x + self.ff(self.norm3(x))


class Transformer2D(nnx.Module):
    """diffusers' `Transformer2DModel` on a feature map: GroupNorm, `proj_in`, transformer blocks
    over the H*W positions, `proj_out`, plus the input.

    `proj_in` / `proj_out` are linears over channels; SD 1.x stores them as 1x1 convs, SD 2.x as
    linears -- the same map, so the converter accepts either.
    x: [B, H, W, C], cond: [B, S, Dc], mask: [B, S] -> [B, H, W, C].
    """

    def __init__(self, channels, cond_dim, heads, *, depth, groups, dtype, rngs: nnx.Rngs):
        if channels % heads:
            raise ValueError(f"width {channels} is not divisible by {heads} attention heads")
        self.norm = group_norm(channels, groups, 1e-6, dtype, rngs)
        self.proj_in = nnx.Linear(channels, channels, dtype=dtype, rngs=rngs)
        block = lambda: TransformerBlock(channels, cond_dim, heads, dtype=dtype, rngs=rngs)  # noqa: E731
        self.transformer_blocks = nnx.List([block() for _ in range(depth)])
        self.proj_out = nnx.Linear(channels, channels, dtype=dtype, rngs=rngs)

    def __call__(self, x, cond, mask) -> jax.Array:
        b, h, w, c = x.shape
        tokens = self.proj_in(self.norm(x).reshape(b, h * w, c))
        for block in self.transformer_blocks:
            tokens = block(tokens, cond, mask)
        return x + self.proj_out(tokens).reshape(b, h, w, c)
