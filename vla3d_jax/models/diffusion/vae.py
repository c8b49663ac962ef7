"""The KL autoencoder that maps RGB and depth images to the latents of the RGB-D goal model.

The layout is Stable Diffusion's (diffusers `AutoencoderKL`) so SD weights load through
`vla3d_jax.models.convert.sd_vae`: encoder -> `quant_conv` -> diagonal Gaussian -> sample ->
`post_quant_conv` -> decoder, down-sampling by 2 per block after the first. Depth goes through
the same autoencoder as RGB, replicated to 3 channels (as the public 3D-VLA code does), after the
normalisation in `normalize_depth`. `encode` / `decode` work on unscaled latents, as in diffusers;
`encode_rgbd` / `decode_rgbd` apply `scaling_factor` and are what the diffusion model sees.

Training from scratch uses `vae_loss`: L1 or L2 reconstruction plus a small KL term. There is no
perceptual (LPIPS) or adversarial term, so a VAE trained here is blurrier than SD's; fine-tuning
SD's own autoencoder is the way to sharp reconstructions.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from vla3d_jax.models.diffusion.blocks import (
    Downsample,
    ResnetBlock,
    SpatialSelfAttention,
    Upsample,
    check_groups,
    conv,
    group_norm,
)

_EPS = 1e-6  # GroupNorm epsilon of SD's autoencoder


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    in_channels: int = 3  # image channels (RGB; depth is replicated to 3)
    out_channels: int = 3  # reconstructed channels
    latent_channels: int = 4  # channels of the latent map
    # Widths; each block after the first halves H and W (4 blocks: 8x down-sampling).
    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    layers_per_block: int = 2  # ResNet blocks per encoder block (the decoder has one more)
    norm_groups: int = 32  # GroupNorm groups; must divide every width
    image_size: int = 256  # side of the square images `inputs_spec` describes
    scaling_factor: float = 0.18215  # latents are multiplied by this for the diffusion model (SD's)
    depth_near: float = 0.1  # metres mapped to -1 by `normalize_depth`
    depth_far: float = 3.0  # metres mapped to +1; farther depth and no-return pixels land here
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        for field in ("in_channels", "out_channels", "latent_channels", "layers_per_block"):
            if getattr(self, field) < 1:
                raise ValueError(f"VAEConfig.{field} must be >= 1, got {getattr(self, field)}")
        object.__setattr__(self, "block_out_channels", tuple(self.block_out_channels))
        if not self.block_out_channels or min(self.block_out_channels) < 1:
            raise ValueError(
                f"VAEConfig.block_out_channels must be positive, got {self.block_out_channels}"
            )
        check_groups("VAEConfig", self.block_out_channels, self.norm_groups)
        if self.image_size < 1 or self.image_size % self.downsample_factor:
            raise ValueError(
                f"VAEConfig.image_size={self.image_size} must be a positive multiple of the "
                f"down-sampling factor {self.downsample_factor}"
            )
        if not 0 <= self.depth_near < self.depth_far:
            raise ValueError(
                "VAEConfig needs 0 <= depth_near < depth_far, got "
                f"{self.depth_near}, {self.depth_far}"
            )
        try:
            floating = jnp.issubdtype(jnp.dtype(self.dtype), jnp.floating)
        except TypeError:
            floating = False
        if not floating:
            raise ValueError(f"VAEConfig.dtype={self.dtype!r} is not a floating dtype name")

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.block_out_channels) - 1)

    @property
    def latent_size(self) -> int:
        return self.image_size // self.downsample_factor

    def create(self, rngs: nnx.Rngs) -> "AutoencoderKL":
        return AutoencoderKL(self, rngs=rngs)

    def inputs_spec(self, batch_size: int = 1) -> dict[str, jax.ShapeDtypeStruct]:
        """RGB uint8 [B, S, S, 3] and metric depth float32 [B, S, S], as `encode_rgbd` takes."""
        s = self.image_size
        return {
            "rgb": jax.ShapeDtypeStruct((batch_size, s, s, 3), jnp.uint8),
            "depth": jax.ShapeDtypeStruct((batch_size, s, s), jnp.float32),
        }

    def fake_inputs(self, rng: jax.Array, batch_size: int = 1) -> dict[str, jax.Array]:
        """Random inputs matching `inputs_spec`, with a few no-return (inf) depth pixels."""
        spec = self.inputs_spec(batch_size)
        k_rgb, k_depth, k_miss = jax.random.split(rng, 3)
        rgb = jax.random.randint(k_rgb, spec["rgb"].shape, 0, 256).astype(jnp.uint8)
        depth = jax.random.uniform(k_depth, spec["depth"].shape, minval=0.3, maxval=2.0)
        depth = jnp.where(jax.random.bernoulli(k_miss, 0.05, depth.shape), jnp.inf, depth)
        return {"rgb": rgb, "depth": depth}


# A CPU-sized autoencoder for tests: 8x down-sampling like SD, 32x32 images -> 4x4 latents.
VAE_DEBUG = VAEConfig(
    block_out_channels=(32, 32, 64, 64), layers_per_block=1, norm_groups=8, image_size=32
)
# Stable Diffusion 1.x / 2.x autoencoder (83.7M parameters), at InstructPix2Pix's 256x256.
VAE_SD = VAEConfig()


class DiagonalGaussian(NamedTuple):
    """The posterior q(z | x): mean and log-variance [B, h, w, latent_channels], float32."""

    mean: jax.Array
    logvar: jax.Array

    def sample(self, rng: jax.Array) -> jax.Array:
        return self.mean + jnp.exp(0.5 * self.logvar) * jax.random.normal(rng, self.mean.shape)

    def mode(self) -> jax.Array:
        return self.mean

    def kl(self) -> jax.Array:
        """KL(q || N(0, I)) summed over the latent axes: [B]."""
        terms = jnp.square(self.mean) + jnp.exp(self.logvar) - 1.0 - self.logvar
        return 0.5 * jnp.sum(terms, axis=(1, 2, 3))


class MidBlock(nnx.Module):
    """ResNet block, single-head self-attention, ResNet block: [B, h, w, C] -> same."""

    def __init__(self, channels: int, groups: int, dtype, rngs: nnx.Rngs):
        kw = dict(groups=groups, eps=_EPS, dtype=dtype, rngs=rngs)
        self.resnets = nnx.List([ResnetBlock(channels, channels, **kw) for _ in range(2)])
        attn = SpatialSelfAttention(channels, groups=groups, eps=_EPS, dtype=dtype, rngs=rngs)
        self.attentions = nnx.List([attn])

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.resnets[1](self.attentions[0](self.resnets[0](x)))


class Stage(nnx.Module):
    """ResNet blocks, then an optional down- or up-sampler (diffusers' Down/UpDecoderBlock2D)."""

    def __init__(self, cin, cout, layers, *, groups, resample: str | None, dtype, rngs):
        widths = [cin] + [cout] * (layers - 1)
        self.resnets = nnx.List(
            [ResnetBlock(w, cout, groups=groups, eps=_EPS, dtype=dtype, rngs=rngs) for w in widths]
        )
        self.downsamplers = nnx.List(
            [Downsample(cout, pad=(0, 1), dtype=dtype, rngs=rngs)] if resample == "down" else []
        )
        self.upsamplers = nnx.List(
            [Upsample(cout, dtype=dtype, rngs=rngs)] if resample == "up" else []
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer in (*self.resnets, *self.downsamplers, *self.upsamplers):
            x = layer(x)
        return x


def _stages(widths, layers, resample, groups, dtype, rngs) -> nnx.List:
    """One `Stage` per width, each fed by the previous one; all but the last one resample."""
    stages = []
    for i, width in enumerate(widths):
        last = i == len(widths) - 1
        cin = widths[max(i - 1, 0)]
        kw = dict(groups=groups, resample=None if last else resample, dtype=dtype, rngs=rngs)
        stages.append(Stage(cin, width, layers, **kw))
    return nnx.List(stages)


class Encoder(nnx.Module):
    """Images [B, H, W, in_channels] in [-1, 1] -> moments [B, H/f, W/f, 2 * latent_channels]."""

    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        dtype, widths, g = jnp.dtype(cfg.dtype), cfg.block_out_channels, cfg.norm_groups
        self.conv_in = conv(cfg.in_channels, widths[0], 3, dtype, rngs)
        self.down_blocks = _stages(widths, cfg.layers_per_block, "down", g, dtype, rngs)
        self.mid_block = MidBlock(widths[-1], g, dtype, rngs)
        self.conv_norm_out = group_norm(widths[-1], g, _EPS, dtype, rngs)
        self.conv_out = conv(widths[-1], 2 * cfg.latent_channels, 3, dtype, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        h = self.conv_in(x)
        for block in self.down_blocks:
            h = block(h)
        h = self.mid_block(h)
        return self.conv_out(jax.nn.silu(self.conv_norm_out(h)))


class Decoder(nnx.Module):
    """Latents [B, h, w, latent_channels] -> images [B, h*f, w*f, out_channels] (about [-1, 1])."""

    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        dtype, g = jnp.dtype(cfg.dtype), cfg.norm_groups
        widths = cfg.block_out_channels[::-1]
        self.conv_in = conv(cfg.latent_channels, widths[0], 3, dtype, rngs)
        self.mid_block = MidBlock(widths[0], g, dtype, rngs)
        self.up_blocks = _stages(widths, cfg.layers_per_block + 1, "up", g, dtype, rngs)
        self.conv_norm_out = group_norm(widths[-1], g, _EPS, dtype, rngs)
        self.conv_out = conv(widths[-1], cfg.out_channels, 3, dtype, rngs)

    def __call__(self, z: jax.Array) -> jax.Array:
        h = self.mid_block(self.conv_in(z))
        for block in self.up_blocks:
            h = block(h)
        return self.conv_out(jax.nn.silu(self.conv_norm_out(h)))


class AutoencoderKL(nnx.Module):
    """The KL autoencoder; see the module docstring. Build with `VAEConfig.create`."""

    def __init__(self, cfg: VAEConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype, lat = jnp.dtype(cfg.dtype), cfg.latent_channels
        self.encoder = Encoder(cfg, rngs=rngs)
        self.quant_conv = conv(2 * lat, 2 * lat, 1, dtype, rngs)
        self.post_quant_conv = conv(lat, lat, 1, dtype, rngs)
        self.decoder = Decoder(cfg, rngs=rngs)

    def _check_images(self, name: str, x: jax.Array, channels: int) -> None:
        f = self.cfg.downsample_factor
        if x.ndim != 4 or x.shape[-1] != channels or x.shape[1] % f or x.shape[2] % f:
            raise ValueError(
                f"{name} must be [B, H, W, {channels}] with H and W multiples of {f}, got {x.shape}"
            )

    def encode(self, x: jax.Array) -> DiagonalGaussian:
        """x: [B, H, W, in_channels] in [-1, 1] -> the posterior over unscaled latents."""
        self._check_images("images", x, self.cfg.in_channels)
        moments = self.quant_conv(self.encoder(x.astype(self.cfg.dtype))).astype(jnp.float32)
        mean, logvar = jnp.split(moments, 2, axis=-1)
        return DiagonalGaussian(mean, jnp.clip(logvar, -30.0, 20.0))

    def decode(self, z: jax.Array) -> jax.Array:
        """z: [B, h, w, latent_channels] unscaled -> images [B, h*f, w*f, out_channels], float32."""
        if z.ndim != 4 or z.shape[-1] != self.cfg.latent_channels:
            raise ValueError(
                f"latents must be [B, h, w, {self.cfg.latent_channels}], got {z.shape}"
            )
        x = self.decoder(self.post_quant_conv(z.astype(self.cfg.dtype)))
        return x.astype(jnp.float32)

    def __call__(self, x: jax.Array, rng: jax.Array | None = None):
        """Reconstruct x: [B, H, W, C] through a posterior sample (the mean without `rng`).
        Returns (reconstruction [B, H, W, out_channels], posterior)."""
        posterior = self.encode(x)
        z = posterior.mode() if rng is None else posterior.sample(rng)
        return self.decode(z), posterior

    def encode_rgbd(self, rgb: jax.Array, depth: jax.Array, rng: jax.Array | None = None):
        """RGB [B, H, W, 3] (uint8, or float in [0, 1]) and metric depth [B, H, W] -> scaled
        latents [B, h, w, 2 * latent_channels]: RGB latents first, then depth latents.

        With `rng` the latents are posterior samples, without it the posterior means
        (InstructPix2Pix samples the goal image and takes the mean of the initial one).
        """
        if rgb.ndim != 4 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:3]:
            raise ValueError(
                f"rgb must be [B, H, W, 3] and depth [B, H, W]; got {rgb.shape}, {depth.shape}"
            )
        images = jnp.concatenate([rgb_to_unit(rgb), depth_to_image(depth, self.cfg)], axis=0)
        posterior = self.encode(images)
        z = posterior.mode() if rng is None else posterior.sample(rng)
        z_rgb, z_depth = jnp.split(z * self.cfg.scaling_factor, 2, axis=0)
        return jnp.concatenate([z_rgb, z_depth], axis=-1)

    def decode_rgbd(self, latents: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Scaled latents [B, h, w, 2 * latent_channels] -> (RGB [B, H, W, 3] float in [0, 1],
        metric depth [B, H, W] in [depth_near, depth_far]: the mean of the 3 decoded channels)."""
        lat = self.cfg.latent_channels
        if latents.ndim != 4 or latents.shape[-1] != 2 * lat:
            raise ValueError(
                f"latents must be [B, h, w, {2 * lat}] (RGB then depth), got {latents.shape}"
            )
        z = (
            jnp.concatenate([latents[..., :lat], latents[..., lat:]], axis=0)
            / self.cfg.scaling_factor
        )
        x_rgb, x_depth = jnp.split(self.decode(z), 2, axis=0)
        rgb = jnp.clip((x_rgb + 1.0) / 2.0, 0.0, 1.0)
        depth = denormalize_depth(
            jnp.mean(x_depth, axis=-1), self.cfg.depth_near, self.cfg.depth_far
        )
        return rgb, depth


def rgb_to_unit(rgb: jax.Array) -> jax.Array:
    """RGB uint8 [0, 255] or float [0, 1] -> float32 [-1, 1], the autoencoder's input range."""
    rgb = rgb.astype(jnp.float32) / 255.0 if rgb.dtype == jnp.uint8 else rgb.astype(jnp.float32)
    return rgb * 2.0 - 1.0


def normalize_depth(depth: jax.Array, near: float, far: float) -> tuple[jax.Array, jax.Array]:
    """Metric z-depth [...] -> (values in [-1, 1], valid [...] bool).

    Linear in metres: `near` -> -1, `far` -> +1, clipped outside. A pixel with no return (inf,
    NaN, or depth <= 0, which some sensors write for a miss) is *not* zero -- zero would read as
    mid-range depth -- but goes to the far plane (+1), like background; `valid` marks the others.
    """
    depth = jnp.asarray(depth, jnp.float32)
    valid = jnp.isfinite(depth) & (depth > 0)
    d = jnp.clip(jnp.where(valid, depth, far), near, far)
    return 2.0 * (d - near) / (far - near) - 1.0, valid


def denormalize_depth(x: jax.Array, near: float, far: float) -> jax.Array:
    """Inverse of `normalize_depth` on [-1, 1] (inputs are clipped to it) -> metres [...]."""
    x = jnp.clip(jnp.asarray(x, jnp.float32), -1.0, 1.0)
    return near + (x + 1.0) / 2.0 * (far - near)


def depth_to_image(depth: jax.Array, cfg: VAEConfig) -> jax.Array:
    """Metric depth [B, H, W] -> a 3-channel image [B, H, W, 3] in [-1, 1] for the autoencoder."""
    x, _ = normalize_depth(depth, cfg.depth_near, cfg.depth_far)
    return jnp.repeat(x[..., None], 3, axis=-1)


@dataclasses.dataclass(frozen=True)
class VAELossConfig:
    recon: str = "l1"  # "l1" or "l2" reconstruction error, mean over pixels and channels
    # KL weight relative to the per-element reconstruction error. The KL is summed over the
    # latent elements and divided by the image elements, so 1e-6 means what it does in LDM.
    kl_weight: float = 1e-6

    def __post_init__(self):
        if self.recon not in ("l1", "l2"):
            raise ValueError(f"VAELossConfig.recon must be 'l1' or 'l2', got {self.recon!r}")
        if self.kl_weight < 0:
            raise ValueError(f"VAELossConfig.kl_weight must be >= 0, got {self.kl_weight}")


def vae_loss(
    model: AutoencoderKL, images: jax.Array, rng: jax.Array, cfg: VAELossConfig = VAELossConfig()
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Training loss on images [B, H, W, C] in [-1, 1] (RGB, or depth from `depth_to_image`).

    Returns (loss, metrics): float32 scalars "loss", "recon", "kl" (per image, summed over the
    latent) and "psnr" (dB on the [0, 1] scale, reconstruction clipped, mean over images).
    """
    images = jnp.asarray(images, jnp.float32)
    recon, posterior = model(images, rng)
    err = recon - images
    rec = jnp.mean(jnp.abs(err)) if cfg.recon == "l1" else jnp.mean(jnp.square(err))
    kl = jnp.mean(posterior.kl())
    loss = rec + cfg.kl_weight * kl / (images[0].size)
    mse01 = jnp.mean(jnp.square(jnp.clip(recon, -1.0, 1.0) - images), axis=(1, 2, 3)) / 4.0
    psnr = jnp.mean(-10.0 * jnp.log10(jnp.maximum(mse01, 1e-10)))
    return loss, {"loss": loss, "recon": rec, "kl": kl, "psnr": psnr}
