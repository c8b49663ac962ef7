"""The latent denoiser of the RGB-D goal model: a UNet2DCondition in Stable Diffusion's layout,
with InstructPix2Pix's image conditioning by channel concatenation.

Input channels (`UNetConfig` defaults): noisy goal latents (RGB 4 + depth 4), then the latents of
the initial scene (RGB 4 + depth 4) = 16; output: the 8-channel prediction for the noisy part.
Cross-attention reads a conditioning sequence cond [B, Lc, Dc] (the projector's output, or CLIP
text) under a key mask [B, Lc]. SD weights load through `vla3d_jax.models.convert.sd_unet`.

Conditioning dropout for classifier-free guidance follows InstructPix2Pix: with u ~ U[0, 1) per
example and p = `cond_dropout`, u < p drops the text only, p <= u < 2p both, 2p <= u < 3p the
image only (p each). Dropped text becomes the null conditioning (`null_cond`: one learned -- or
zero -- token, the rest masked); a dropped image zeroes the initial-scene latents. Samplers ask
for the unconditional branches explicitly with `drop_text` / `drop_image`.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import nnx

from vla3d_jax.models.diffusion.blocks import (
    Downsample,
    ResnetBlock,
    Transformer2D,
    Upsample,
    check_groups,
    conv,
    group_norm,
)

_EPS = 1e-5  # GroupNorm epsilon of SD's UNet ResNet blocks


@dataclasses.dataclass(frozen=True)
class UNetConfig:
    in_channels: int = 16  # noisy goal latents (out_channels) + initial-scene latents
    out_channels: int = 8  # the prediction for the noisy goal latents (RGB 4 + depth 4)
    cond_image_channels: int = 8  # trailing input channels holding the initial-scene latents
    # Widths; each block after the first halves H and W.
    block_out_channels: tuple[int, ...] = (320, 640, 1280, 1280)
    # Which down blocks (and the mirrored up blocks) carry cross-attention transformers.
    cross_attention: tuple[bool, ...] = (True, True, True, False)
    # Heads per block (SD 1.x: 8 everywhere; SD 2.x: width / 64).
    attention_heads: tuple[int, ...] = (8, 8, 8, 8)
    layers_per_block: int = 2  # ResNet blocks per down block (up blocks have one more)
    transformer_depth: int = 1  # transformer blocks per attention layer
    norm_groups: int = 32  # GroupNorm groups; must divide every width
    cross_attention_dim: int = 768  # Dc, width of the conditioning tokens (CLIP ViT-L/14: 768)
    cond_len: int = 77  # Lc that `inputs_spec` describes (CLIP's 77 text tokens)
    sample_size: int = 32  # latent side that `inputs_spec` describes (256-pixel images / 8)
    cond_dropout: float = 0.05  # p of each InstructPix2Pix dropout case (text / both / image)
    # Dropped text becomes one null token: "learned" (trained, zero at init) or "zeros" (fixed).
    null_text: str = "learned"
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        for field in ("block_out_channels", "cross_attention", "attention_heads"):
            object.__setattr__(self, field, tuple(getattr(self, field)))
        n = len(self.block_out_channels)
        if n < 1 or min(self.block_out_channels) < 1:
            raise ValueError(
                f"UNetConfig.block_out_channels must be positive, got {self.block_out_channels}"
            )
        for field in ("cross_attention", "attention_heads"):
            if len(getattr(self, field)) != n:
                raise ValueError(
                    f"UNetConfig.{field} needs one entry per block ({n}), "
                    f"got {getattr(self, field)}"
                )
        for w, h in zip(self.block_out_channels, self.attention_heads, strict=True):
            if h < 1 or w % h:
                raise ValueError(f"UNetConfig.attention_heads: {h} heads do not divide width {w}")
        check_groups("UNetConfig", self.block_out_channels, self.norm_groups)
        positive = ("out_channels", "layers_per_block", "transformer_depth", "cross_attention_dim")
        for field in positive:
            if getattr(self, field) < 1:
                raise ValueError(f"UNetConfig.{field} must be >= 1, got {getattr(self, field)}")
        if (
            self.cond_image_channels < 0
            or self.in_channels != self.out_channels + self.cond_image_channels
        ):
            raise ValueError(
                f"UNetConfig.in_channels={self.in_channels} must be out_channels "
                f"({self.out_channels}) + cond_image_channels ({self.cond_image_channels})"
            )
        if not 0.0 <= self.cond_dropout <= 1.0 / 3.0:
            raise ValueError(
                f"UNetConfig.cond_dropout must be in [0, 1/3], got {self.cond_dropout}"
            )
        if self.null_text not in ("learned", "zeros"):
            raise ValueError(
                f"UNetConfig.null_text must be 'learned' or 'zeros', got {self.null_text!r}"
            )
        if self.sample_size < 1 or self.sample_size % self.downsample_factor or self.cond_len < 1:
            raise ValueError(
                f"UNetConfig.sample_size={self.sample_size} must be a multiple of "
                f"{self.downsample_factor} and cond_len={self.cond_len} >= 1"
            )
        try:
            floating = jnp.issubdtype(jnp.dtype(self.dtype), jnp.floating)
        except TypeError:
            floating = False
        if not floating:
            raise ValueError(f"UNetConfig.dtype={self.dtype!r} is not a floating dtype name")

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    def create(self, rngs: nnx.Rngs) -> "UNet":
        return UNet(self, rngs=rngs)

    def inputs_spec(self, batch_size: int = 1) -> dict[str, jax.ShapeDtypeStruct]:
        """x_t [B, S, S, in_channels], t [B] int32, cond [B, Lc, Dc], cond_mask [B, Lc] bool."""
        b, s = batch_size, self.sample_size
        return {
            "x_t": jax.ShapeDtypeStruct((b, s, s, self.in_channels), jnp.float32),
            "t": jax.ShapeDtypeStruct((b,), jnp.int32),
            "cond": jax.ShapeDtypeStruct((b, self.cond_len, self.cross_attention_dim), jnp.float32),
            "cond_mask": jax.ShapeDtypeStruct((b, self.cond_len), jnp.bool_),
        }

    def fake_inputs(self, rng: jax.Array, batch_size: int = 1) -> dict[str, jax.Array]:
        """Random inputs matching `inputs_spec`; masks keep the first token and ~half the rest."""
        spec = self.inputs_spec(batch_size)
        k_x, k_t, k_c, k_m = jax.random.split(rng, 4)
        mask = jax.random.bernoulli(k_m, 0.5, spec["cond_mask"].shape).at[:, 0].set(True)
        return {
            "x_t": jax.random.normal(k_x, spec["x_t"].shape),
            "t": jax.random.randint(k_t, spec["t"].shape, 0, 1000),
            "cond": jax.random.normal(k_c, spec["cond"].shape),
            "cond_mask": mask,
        }


# A CPU-sized UNet for tests: two blocks, 8x8 latents (64-pixel images), 32-wide conditioning.
UNET_DEBUG = UNetConfig(
    block_out_channels=(32, 64),
    cross_attention=(True, True),
    attention_heads=(2, 4),
    layers_per_block=1,
    norm_groups=8,
    cross_attention_dim=32,
    cond_len=8,
    sample_size=8,
)
# Stable Diffusion 1.x sized (SD 1.4 is what the paper names), widened to 16 -> 8 channels.
UNET_SD1 = UNetConfig()
# Stable Diffusion 2.x sized (what the public 3D-VLA code fine-tunes): 64-wide heads, OpenCLIP-H.
UNET_SD2 = UNetConfig(attention_heads=(5, 10, 20, 20), cross_attention_dim=1024)


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10000.0) -> jax.Array:
    """Sinusoidal embedding of (possibly fractional) timesteps t: [B] -> [B, dim], float32.

    SD's convention (`flip_sin_to_cos=True`, `freq_shift=0`): cosines first, frequencies
    max_period ** (-i / (dim / 2)).
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(t, jnp.float32)[:, None] * freqs[None, :]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    return jnp.pad(emb, ((0, 0), (0, dim % 2)))


def sample_dropout(rng: jax.Array, batch_size: int, p: float) -> tuple[jax.Array, jax.Array]:
    """InstructPix2Pix's dropout cases -> (drop_text [B], drop_image [B]) bool; see module doc."""
    u = jax.random.uniform(rng, (batch_size,))
    return u < 2 * p, (u >= p) & (u < 3 * p)


class TimestepEmbedding(nnx.Module):
    """linear_1 -> SiLU -> linear_2 on the sinusoidal embedding: [B, C0] -> [B, 4 C0]."""

    def __init__(self, dim: int, out: int, dtype, rngs: nnx.Rngs):
        self.linear_1 = nnx.Linear(dim, out, dtype=dtype, rngs=rngs)
        self.linear_2 = nnx.Linear(out, out, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.linear_2(jax.nn.silu(self.linear_1(x)))


class Block(nnx.Module):
    """A down, mid or up block: ResNet blocks, each optionally followed by cross-attention, then
    an optional resampler. `skip` lists, per ResNet block, the width of the skip connection it
    concatenates (up blocks) or 0 (down / mid blocks)."""

    def __init__(self, cin, cout, skip, *, attend, heads, resample, cfg: UNetConfig, rngs):
        dtype, g, temb = jnp.dtype(cfg.dtype), cfg.norm_groups, 4 * cfg.block_out_channels[0]
        kw = dict(groups=g, eps=_EPS, temb_dim=temb, dtype=dtype, rngs=rngs)
        widths = [cin] + [cout] * (len(skip) - 1)
        self.resnets = nnx.List(
            [ResnetBlock(w + s, cout, **kw) for w, s in zip(widths, skip, strict=True)]
        )
        n_attn = len(skip) if attend else 0
        tkw = dict(depth=cfg.transformer_depth, groups=g, dtype=dtype, rngs=rngs)
        self.attentions = nnx.List(
            [Transformer2D(cout, cfg.cross_attention_dim, heads, **tkw) for _ in range(n_attn)]
        )
        down = [Downsample(cout, pad=1, dtype=dtype, rngs=rngs)] if resample == "down" else []
        self.downsamplers = nnx.List(down)
        self.upsamplers = nnx.List(
            [Upsample(cout, dtype=dtype, rngs=rngs)] if resample == "up" else []
        )

    def __call__(self, h, temb, cond, mask, skips=()) -> tuple[jax.Array, list[jax.Array]]:
        """h: [B, H, W, cin]; skips: arrays for up blocks, consumed last-first.
        Returns (output, the states a down block hands to the skip stack)."""
        skips, states = list(skips), []
        for i, resnet in enumerate(self.resnets):
            if skips:
                h = jnp.concatenate([h, skips.pop()], axis=-1)
            h = resnet(h, temb)
            if self.attentions:
                h = self.attentions[i](h, cond, mask)
            states.append(h)
        for sampler in (*self.downsamplers, *self.upsamplers):
            h = sampler(h)
            states.append(h)
        return h, states


class MidBlock(nnx.Module):
    """ResNet, cross-attention transformer, ResNet at the lowest resolution."""

    def __init__(self, channels: int, heads: int, cfg: UNetConfig, rngs: nnx.Rngs):
        dtype, g, temb = jnp.dtype(cfg.dtype), cfg.norm_groups, 4 * cfg.block_out_channels[0]
        kw = dict(groups=g, eps=_EPS, temb_dim=temb, dtype=dtype, rngs=rngs)
        self.resnets = nnx.List([ResnetBlock(channels, channels, **kw) for _ in range(2)])
        tkw = dict(depth=cfg.transformer_depth, groups=g, dtype=dtype, rngs=rngs)
        self.attentions = nnx.List([Transformer2D(channels, cfg.cross_attention_dim, heads, **tkw)])

    def __call__(self, h, temb, cond, mask) -> jax.Array:
        h = self.resnets[0](h, temb)
        return self.resnets[1](self.attentions[0](h, cond, mask), temb)


class UNet(nnx.Module):
    """The conditional latent denoiser; see the module docstring. Build with `UNetConfig.create`."""

    def __init__(self, cfg: UNetConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype, widths, n = jnp.dtype(cfg.dtype), cfg.block_out_channels, len(cfg.block_out_channels)
        self.conv_in = conv(cfg.in_channels, widths[0], 3, dtype, rngs)
        self.time_embedding = TimestepEmbedding(widths[0], 4 * widths[0], dtype, rngs)
        layers = cfg.layers_per_block
        down = []
        for i, w in enumerate(widths):
            resample = "down" if i < n - 1 else None
            cin = widths[max(i - 1, 0)]
            kw = dict(
                attend=cfg.cross_attention[i], heads=cfg.attention_heads[i], cfg=cfg, rngs=rngs
            )
            down.append(Block(cin, w, [0] * layers, resample=resample, **kw))
        self.down_blocks = nnx.List(down)
        self.mid_block = MidBlock(widths[-1], cfg.attention_heads[-1], cfg, rngs)
        # Up block i mirrors down block n-1-i; its ResNets read the skip stack last-first: the
        # down block's own states, then the output of the block before it.
        rev, up = widths[::-1], []
        for i, w in enumerate(rev):
            skip = [w] * layers + [rev[min(i + 1, n - 1)]]
            resample = "up" if i < n - 1 else None
            j = n - 1 - i
            kw = dict(
                attend=cfg.cross_attention[j], heads=cfg.attention_heads[j], cfg=cfg, rngs=rngs
            )
            up.append(Block(rev[max(i - 1, 0)], w, skip, resample=resample, **kw))
        self.up_blocks = nnx.List(up)
        self.conv_norm_out = group_norm(widths[0], cfg.norm_groups, _EPS, dtype, rngs)
        self.conv_out = conv(widths[0], cfg.out_channels, 3, dtype, rngs)
        if cfg.null_text == "learned":
            self.null_text_embedding = nnx.Param(jnp.zeros((1, cfg.cross_attention_dim)))

    def null_cond(self, batch_size: int, length: int) -> tuple[jax.Array, jax.Array]:
        """The null text conditioning: cond [B, Lc, Dc] holding the null token at position 0 (the
        rest zero) and cond_mask [B, Lc] selecting only it."""
        dim = self.cfg.cross_attention_dim
        token = (
            self.null_text_embedding[...]
            if self.cfg.null_text == "learned"
            else jnp.zeros((1, dim))
        )
        cond = jnp.zeros((batch_size, length, dim)).at[:, :1].set(token)
        mask = jnp.zeros((batch_size, length), bool).at[:, 0].set(True)
        return cond, mask

    def _check(self, x_t, t, cond, cond_mask) -> None:
        cfg, b = self.cfg, x_t.shape[0]
        f = cfg.downsample_factor
        if (
            x_t.ndim != 4
            or x_t.shape[-1] != cfg.in_channels
            or x_t.shape[1] % f
            or x_t.shape[2] % f
        ):
            raise ValueError(
                f"x_t must be [B, h, w, {cfg.in_channels}] with h, w multiples of {f}, "
                f"got {x_t.shape}"
            )
        if jnp.shape(t) != (b,):
            raise ValueError(f"t must be [B] = [{b}], got {jnp.shape(t)}")
        if cond.ndim != 3 or cond.shape[0] != b or cond.shape[-1] != cfg.cross_attention_dim:
            raise ValueError(f"cond must be [{b}, Lc, {cfg.cross_attention_dim}], got {cond.shape}")
        if cond_mask.shape != cond.shape[:2]:
            raise ValueError(f"cond_mask must be [B, Lc] = {cond.shape[:2]}, got {cond_mask.shape}")

    def __call__(
        self,
        x_t: jax.Array,
        t: jax.Array,
        cond: jax.Array,
        cond_mask: jax.Array,
        *,
        rng: jax.Array | None = None,
        drop_text: jax.Array | None = None,
        drop_image: jax.Array | None = None,
    ) -> jax.Array:
        """Predict for x_t: [B, h, w, in_channels] at timesteps t: [B] under cond: [B, Lc, Dc]
        with cond_mask: [B, Lc] -> [B, h, w, out_channels] float32.

        `rng` (training) draws the InstructPix2Pix conditioning dropout; `drop_text` /
        `drop_image` ([B] bool, e.g. for guidance) force it. cond_mask needs a valid token per row.
        """
        cfg, b = self.cfg, x_t.shape[0]
        cond_mask = jnp.asarray(cond_mask).astype(bool)
        self._check(x_t, t, cond, cond_mask)
        no = jnp.zeros((b,), bool)
        drop_t = no if drop_text is None else jnp.asarray(drop_text, bool)
        drop_i = no if drop_image is None else jnp.asarray(drop_image, bool)
        if drop_t.shape != (b,) or drop_i.shape != (b,):
            raise ValueError(
                f"drop_text / drop_image must be [B] = [{b}] bool, got "
                f"{drop_t.shape}, {drop_i.shape}"
            )
        if rng is not None and cfg.cond_dropout > 0:
            rand_t, rand_i = sample_dropout(rng, b, cfg.cond_dropout)
            drop_t, drop_i = drop_t | rand_t, drop_i | rand_i
        null, null_mask = self.null_cond(b, cond.shape[1])
        cond = jnp.where(drop_t[:, None, None], null, cond)
        cond_mask = jnp.where(drop_t[:, None], null_mask, cond_mask)
        if cfg.cond_image_channels:
            noisy, scene = x_t[..., : cfg.out_channels], x_t[..., cfg.out_channels :]
            scene = jnp.where(drop_i[:, None, None, None], 0.0, scene).astype(x_t.dtype)
            x_t = jnp.concatenate([noisy, scene], axis=-1)

        dtype = jnp.dtype(cfg.dtype)
        temb = self.time_embedding(timestep_embedding(t, cfg.block_out_channels[0]).astype(dtype))
        cond = cond.astype(dtype)
        h = self.conv_in(x_t.astype(dtype))
        skips = [h]
        for block in self.down_blocks:
            h, states = block(h, temb, cond, cond_mask)
            skips += states
        h = self.mid_block(h, temb, cond, cond_mask)
        for block in self.up_blocks:
            n = len(block.resnets)
            h, _ = block(h, temb, cond, cond_mask, skips[-n:])
            skips = skips[:-n]
        h = self.conv_out(jax.nn.silu(self.conv_norm_out(h)))
        return h.astype(jnp.float32)
