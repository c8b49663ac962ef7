"""The goal-generation models that diffusion training and the alignment stage share: an RGB-D goal
model (frozen KL autoencoder + latent UNet) and a point-cloud goal model (point transformer), each
with a text conditioner standing in for the projector until the alignment stage replaces it.

Both models read loader batches (`data/pipeline.Loader`, `goal_fields=True`) and share one API:

    cond, cond_mask = model.text_condition(batch)                  # [B, L, model.cond_dim], [B, L]
    loss, metrics = model.denoising_loss(batch, rng, cond, cond_mask)   # masked by has_goal
    goals = model.sample(batch, rng, cond, cond_mask, steps=50)    # jit-able, a lax.scan

The goal image is view 0 of the loader's views (the static camera), the initial image view 0 of
the first scene; depth goes through the same autoencoder, replicated to 3 channels. Point clouds
are lifted from that view, table removed and normalised as `goal_clouds` describes.

What is diffused (`GoalDiffusion`): by default the *change* from the initial state -- goal
latents minus initial latents, goal points minus initial points -- with the network predicting
that change directly ("sample" prediction) from a zero-initialised output layer, so an untrained
model predicts "nothing changes" (the copy baseline) and learning only has to add what moves.
`residual=False` with "epsilon" is the InstructPix2Pix / Point-E recipe (what pretrained Stable
Diffusion weights expect). Conditioning dropout (5%) trains the null branches that classifier-
free guidance needs; for the RGB-D model it is InstructPix2Pix's three cases (text, both, image).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax.models.diffusion import goal_clouds, samplers
from vla3d_jax.models.diffusion.blocks import Attention, FeedForward
from vla3d_jax.models.diffusion.goal_base import (
    Batch,
    GoalDiffusion,
    as_epsilon,
    check_dtype,
    diffusion_loss,
    fake_frames,
    fake_prompts,
    is_one,
    noise_step,
    run_sampler,
    sample_mask_of,
)
from vla3d_jax.models.diffusion.goal_clouds import CloudConfig
from vla3d_jax.models.diffusion.point import PointDiffusionConfig, PointDiffusionTransformer
from vla3d_jax.models.diffusion.unet import UNet, UNetConfig, sample_dropout
from vla3d_jax.models.diffusion.vae import AutoencoderKL, VAEConfig

DECODES = ("residual", "direct")


# ------------------------------------------------------------------------------------ text


@dataclasses.dataclass(frozen=True)
class TextConfig:
    vocab_size: int = 1200  # the tokenizer's vocabulary (read it from the tokenizer)
    max_len: int = 64  # prompt ids per sample (LoaderConfig.max_prompt_tokens) at most
    width: int = 256  # conditioning width: the goal model's cond_dim
    depth: int = 2  # self-attention blocks over the embedded prompt (0: embeddings only)
    num_heads: int = 4
    dtype: str = "float32"  # compute dtype; parameters stay float32

    def __post_init__(self):
        for field in ("vocab_size", "max_len", "width", "num_heads"):
            if getattr(self, field) < 1:
                raise ValueError(f"TextConfig.{field} must be >= 1, got {getattr(self, field)}")
        if self.depth < 0 or self.width % self.num_heads:
            raise ValueError(
                f"TextConfig needs depth >= 0 and num_heads dividing width, got depth "
                f"{self.depth}, {self.num_heads} heads for width {self.width}"
            )
        check_dtype("TextConfig", self.dtype)


class TextBlock(nnx.Module):
    """Pre-LN self-attention under the prompt's key mask, then a GEGLU feed-forward."""

    def __init__(self, width: int, heads: int, dtype, rngs: nnx.Rngs):
        self.norm1 = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)
        self.attn = Attention(width, width, heads, qkv_bias=False, dtype=dtype, rngs=rngs)
        self.norm2 = nnx.LayerNorm(width, dtype=dtype, rngs=rngs)
        self.ff = FeedForward(width, mult=2, dtype=dtype, rngs=rngs)

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        x = x + self.attn(self.norm1(x), mask=mask)
        return x + self.ff(self.norm2(x))


class TextConditioner(nnx.Module):
    """Prompt ids -> a conditioning sequence: token embeddings over the tokenizer's vocabulary plus
    learned positions, a few self-attention blocks and a final LayerNorm."""

    def __init__(self, cfg: TextConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        dtype = jnp.dtype(cfg.dtype)
        self.embed = nnx.Embed(cfg.vocab_size, cfg.width, rngs=rngs)
        self.positions = nnx.Param(
            0.02 * jax.random.normal(rngs.params(), (cfg.max_len, cfg.width))
        )
        self.blocks = nnx.List(
            [TextBlock(cfg.width, cfg.num_heads, dtype, rngs) for _ in range(cfg.depth)]
        )
        self.norm = nnx.LayerNorm(cfg.width, dtype=dtype, rngs=rngs)

    def __call__(self, ids: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
        """ids [B, L] int, mask [B, L] (L <= max_len) -> (cond [B, L, width] f32, mask bool)."""
        ids, mask = jnp.asarray(ids), jnp.asarray(mask).astype(bool)
        if ids.ndim != 2 or mask.shape != ids.shape or ids.shape[1] > self.cfg.max_len:
            raise ValueError(
                f"prompt ids and mask must be [B, L] with L <= {self.cfg.max_len}, got "
                f"{ids.shape} and {mask.shape}"
            )
        x = self.embed(ids) + self.positions[: ids.shape[1]]
        x = x.astype(self.cfg.dtype)
        for block in self.blocks:
            x = block(x, mask)
        return self.norm(x).astype(jnp.float32), mask


# ------------------------------------------------------------------------------------ RGB-D


@dataclasses.dataclass(frozen=True)
class RGBDGoalConfig:
    """The RGB-D goal model; `vae.scaling_factor` makes the latents about unit variance."""

    vae: VAEConfig = VAEConfig()
    unet: UNetConfig = UNetConfig()
    text: TextConfig = TextConfig()
    diffusion: GoalDiffusion = GoalDiffusion()
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the images (`fake_batch`)
    # "residual": goal = initial image + decode(goal latents) - decode(initial latents), so the
    # autoencoder's blur cancels where nothing changes; "direct": goal = decode(goal latents).
    decode: str = "residual"
    guidance: tuple[float, float] = (1.0, 1.0)  # default (image, text) guidance of `sample`
    zero_init_output: bool = True  # the UNet's output conv starts at zero

    def __post_init__(self):
        object.__setattr__(self, "image_size", tuple(self.image_size))
        object.__setattr__(self, "guidance", tuple(float(g) for g in self.guidance))
        lat = 2 * self.vae.latent_channels
        if self.unet.out_channels != lat or self.unet.cond_image_channels != lat:
            raise ValueError(
                f"RGBDGoalConfig: the UNet must take {lat} noisy + {lat} initial latent channels "
                f"and predict {lat} (VAE latent_channels {self.vae.latent_channels} x RGB, depth); "
                f"got out_channels {self.unet.out_channels}, cond_image_channels "
                f"{self.unet.cond_image_channels}"
            )
        if self.unet.cross_attention_dim != self.text.width:
            raise ValueError(
                f"RGBDGoalConfig: text.width {self.text.width} must equal the UNet's "
                f"cross_attention_dim {self.unet.cross_attention_dim}"
            )
        factor = self.vae.downsample_factor * self.unet.downsample_factor
        if len(self.image_size) != 2 or any(s % factor for s in self.image_size):
            raise ValueError(
                f"RGBDGoalConfig.image_size {self.image_size} must be (H, W) multiples of {factor} "
                "(autoencoder x UNet down-sampling)"
            )
        if self.decode not in DECODES:
            raise ValueError(f"RGBDGoalConfig.decode must be one of {DECODES}, got {self.decode!r}")
        if len(self.guidance) != 2:
            raise ValueError(f"RGBDGoalConfig.guidance must be (image, text), got {self.guidance}")

    def create(self, rngs: nnx.Rngs) -> "RGBDGoalModel":
        return RGBDGoalModel(self, rngs=rngs)

    def fake_batch(self, rng: jax.Array, batch_size: int = 2) -> dict[str, np.ndarray]:
        """Random loader-shaped inputs of `denoising_loss` / `sample` (see `fake_frames`)."""
        k_frames, k_text = jax.random.split(rng)
        frames = fake_frames(k_frames, batch_size, *self.image_size)
        return frames | fake_prompts(k_text, self.text, batch_size)


def start_images(batch: Batch) -> dict[str, jax.Array]:
    """View 0 of the first scene (the initial state): rgb uint8 [B, H, W, 3], depth [B, H, W]
    metres. All that sampling reads."""
    return {"start_rgb": batch["rgb"][:, 0, 0], "start_depth": batch["depth"][:, 0, 0]}


def goal_images(batch: Batch) -> dict[str, jax.Array]:
    """`start_images` and view 0 of the goal frame, as "goal_rgb" / "goal_depth"."""
    return start_images(batch) | {
        "goal_rgb": batch["goal_rgb"][:, 0],
        "goal_depth": batch["goal_depth"][:, 0],
    }


class RGBDGoalModel(nnx.Module):
    """Frozen `vae` (trained first), latent `unet` and `text` conditioner; see the module doc."""

    def __init__(self, cfg: RGBDGoalConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.vae = AutoencoderKL(cfg.vae, rngs=rngs)
        self.unet = UNet(cfg.unet, rngs=rngs)
        self.text = TextConditioner(cfg.text, rngs=rngs)
        if cfg.zero_init_output:
            conv = self.unet.conv_out
            conv.kernel[...] = jnp.zeros_like(conv.kernel[...])
            conv.bias[...] = jnp.zeros_like(conv.bias[...])

    @property
    def cond_dim(self) -> int:
        return self.cfg.unet.cross_attention_dim

    def text_condition(self, batch: Batch) -> tuple[jax.Array, jax.Array]:
        return self.text(batch["prompt_ids"], batch["prompt_mask"])

    def encode(self, rgb: jax.Array, depth: jax.Array) -> jax.Array:
        """Scaled posterior-mean latents [B, h, w, 8] (RGB then depth); no gradient."""
        return jax.lax.stop_gradient(self.vae.encode_rgbd(rgb, depth))

    def _unet(self, x_t, t, start, cond, cond_mask, drop_text, drop_image):
        x = jnp.concatenate([x_t, start], axis=-1)
        return self.unet(x, t, cond, cond_mask, drop_text=drop_text, drop_image=drop_image)

    def denoising_loss(
        self, batch: Batch, rng: jax.Array, cond, cond_mask, sample_mask=None
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Denoising loss over the samples in `sample_mask` [B] (default `has_goal`)."""
        spec, im = self.cfg.diffusion, goal_images(batch)
        b = im["start_rgb"].shape[0]
        both = self.encode(
            jnp.concatenate([im["start_rgb"], im["goal_rgb"]]),
            jnp.concatenate([im["start_depth"], im["goal_depth"]]),
        )
        z_start, z_goal = both[:b], both[b:]
        x0 = z_goal - z_start if spec.residual else z_goal
        rng_noise, rng_drop = jax.random.split(rng)
        schedule, t, noise, x_t = noise_step(spec, x0, rng_noise)
        drop_text, drop_image = sample_dropout(rng_drop, b, spec.cond_dropout)
        pred = self._unet(x_t, t, z_start, cond, cond_mask, drop_text, drop_image)
        mask = sample_mask_of(batch, sample_mask)
        loss, metrics = diffusion_loss(spec, schedule, pred, x0, noise, x_t, t, mask)
        return loss, metrics | {"goal_fraction": jnp.mean(mask.astype(jnp.float32))}

    def sample(
        self, batch: Batch, rng: jax.Array, cond, cond_mask, *, steps: int | None = None,
        guidance: float | tuple[float, float] | None = None,
    ) -> dict[str, jax.Array]:  # fmt: skip
        """Goal images for the batch's initial images: "rgb" [B, H, W, 3] float in [0, 1],
        "depth" [B, H, W] metres, "latents" [B, h, w, 8]. DDIM (eta 0) over `steps` (default
        the config's 50); `guidance` is (image, text) scales or one text scale (the image's
        then 1); a Python 1 skips that branch. Call inside jax.jit."""
        spec = self.cfg.diffusion
        steps = spec.sample_steps if steps is None else steps
        guidance = self.cfg.guidance if guidance is None else guidance
        image_scale, text_scale = (
            (1.0, guidance) if not isinstance(guidance, tuple | list) else tuple(guidance)
        )
        im = start_images(batch)
        z_start = self.encode(im["start_rgb"], im["start_depth"])
        b = z_start.shape[0]
        schedule = spec.make_schedule()
        no, yes = jnp.zeros((b,), bool), jnp.ones((b,), bool)
        full = {"start": z_start, "cond": cond, "mask": cond_mask, "text": no, "image": no}
        image_only = full | {"text": yes}
        nothing = image_only | {"image": yes}

        def denoise(x_t, t, c):
            pred = self._unet(x_t, t, c["start"], c["cond"], c["mask"], c["text"], c["image"])
            return as_epsilon(spec, schedule, x_t, pred, t)

        if is_one(image_scale) and is_one(text_scale):
            model_fn = samplers.conditional(denoise, full)
        elif is_one(image_scale):
            model_fn = samplers.guided(denoise, full, image_only, text_scale)
        else:
            model_fn = samplers.guided_two_scale(
                denoise, full, image_only, nothing, image_scale, text_scale
            )
        x0 = run_sampler(spec, model_fn, z_start.shape, rng, steps)
        latents = z_start + x0 if spec.residual else x0
        return {**self.decode(latents, z_start, im), "latents": latents}

    def decode(self, latents, z_start, images: dict) -> dict[str, jax.Array]:
        """Latents -> "rgb" [B, H, W, 3] in [0, 1] and "depth" [B, H, W] metres (see `decode`)."""
        if self.cfg.decode == "direct":
            rgb, depth = self.vae.decode_rgbd(latents)
            return {"rgb": rgb, "depth": depth}
        b = latents.shape[0]
        rgb, depth = self.vae.decode_rgbd(jnp.concatenate([latents, z_start]))
        start_rgb = jnp.asarray(images["start_rgb"], jnp.float32) / 255.0
        out_rgb = jnp.clip(start_rgb + rgb[:b] - rgb[b:], 0.0, 1.0)
        start_depth = jnp.asarray(images["start_depth"], jnp.float32)
        returned = jnp.isfinite(start_depth) & (start_depth > 0)
        out_depth = jnp.where(returned, start_depth + depth[:b] - depth[b:], depth[:b])
        return {"rgb": out_rgb, "depth": jnp.maximum(out_depth, self.cfg.vae.depth_near)}


# ----------------------------------------------------------------------------------- points


@dataclasses.dataclass(frozen=True)
class PointGoalConfig:
    """The point-cloud goal model. Of `net`, only the architecture is used (its own schedule,
    prediction and sampling fields are superseded by `diffusion` and `guidance`)."""

    net: PointDiffusionConfig = PointDiffusionConfig(cond_dim=256)
    text: TextConfig = TextConfig()
    diffusion: GoalDiffusion = GoalDiffusion()
    clouds: CloudConfig = CloudConfig()
    image_size: tuple[int, int] = (128, 128)  # (H, W) of the lifted view (`fake_batch`)
    guidance: float = 1.0  # default text guidance of `sample` (1: no unconditional branch)

    def __post_init__(self):
        object.__setattr__(self, "image_size", tuple(self.image_size))
        if self.net.cond_dim != self.text.width:
            raise ValueError(
                f"PointGoalConfig: text.width {self.text.width} must equal net.cond_dim "
                f"{self.net.cond_dim}"
            )
        if self.net.out_channels != 6:
            raise ValueError(f"PointGoalConfig: net must predict xyzrgb (6), not {self.net}")
        if self.clouds.num_points > self.image_size[0] * self.image_size[1]:
            raise ValueError(
                f"PointGoalConfig.clouds.num_points={self.clouds.num_points} exceeds the "
                f"{self.image_size[0] * self.image_size[1]} pixels of a view"
            )

    def create(self, rngs: nnx.Rngs) -> "PointGoalModel":
        return PointGoalModel(self, rngs=rngs)

    def fake_batch(self, rng: jax.Array, batch_size: int = 2) -> dict[str, np.ndarray]:
        k_frames, k_text = jax.random.split(rng)
        frames = fake_frames(k_frames, batch_size, *self.image_size)
        return frames | fake_prompts(k_text, self.text, batch_size)


class PointGoalModel(nnx.Module):
    """Point transformer `net` and `text` conditioner; see the module docstring."""

    def __init__(self, cfg: PointGoalConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.net = PointDiffusionTransformer(cfg.net, rngs=rngs)
        self.text = TextConditioner(cfg.text, rngs=rngs)

    @property
    def cond_dim(self) -> int:
        return self.cfg.net.cond_dim

    def text_condition(self, batch: Batch) -> tuple[jax.Array, jax.Array]:
        return self.text(batch["prompt_ids"], batch["prompt_mask"])

    def denoising_loss(
        self, batch: Batch, rng: jax.Array, cond, cond_mask, sample_mask=None
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Denoising loss over the points of the samples in `sample_mask` [B] (default
        `has_goal`); the clouds and per-point targets come from `goal_clouds.training_pair`."""
        spec = self.cfg.diffusion
        rng_points, rng_noise, rng_drop = jax.random.split(rng, 3)
        pair = goal_clouds.training_pair(self.cfg.clouds, batch, rng_points)
        start, target = pair["start"], pair["target"]
        x0 = target - start if spec.residual else target
        schedule, t, noise, x_t = noise_step(spec, x0, rng_noise)
        null = jax.random.bernoulli(rng_drop, spec.cond_dropout, (x0.shape[0],))
        mask = pair["point_mask"] & sample_mask_of(batch, sample_mask)[:, None]
        pred = self.net(x_t, t, start, cond, cond_mask, null_cond=null, point_mask=mask)
        loss, metrics = diffusion_loss(spec, schedule, pred, x0, noise, x_t, t, mask)
        metrics |= {
            "point_fraction": jnp.mean(mask.astype(jnp.float32)),
            "pinned_fraction": jnp.sum(pair["pinned"] & mask) / jnp.maximum(jnp.sum(mask), 1),
        }
        return loss, metrics

    def sample(
        self, batch: Batch, rng: jax.Array, cond, cond_mask, *, steps: int | None = None,
        guidance: float | None = None,
    ) -> dict[str, jax.Array]:  # fmt: skip
        """Goal clouds for the batch's initial view: "cloud" [B, N, 6] (xyz metres in the world,
        rgb in [0, 1]), "start_cloud" [B, N, 6] (the initial points, same units) and "point_mask"
        [B, N]. When the batch holds goal frames, also "goal_cloud" / "goal_mask": the true goal
        drawn with the same pixel scores (for evaluation; the prediction never reads it).
        DDIM (eta 0) over `steps`, text guidance `guidance` (a Python 1 skips the null branch)."""
        spec, clouds = self.cfg.diffusion, self.cfg.clouds
        steps = spec.sample_steps if steps is None else steps
        scale = self.cfg.guidance if guidance is None else guidance
        rng_points, rng_sample = jax.random.split(rng)
        s = goal_clouds.start_cloud(clouds, batch, rng_points)
        start, mask = s["start"], s["point_mask"]
        b = start.shape[0]
        schedule = spec.make_schedule()
        full = {"start": start, "cond": cond, "mask": cond_mask, "null": jnp.zeros((b,), bool)}

        def denoise(x_t, t, c):
            pred = self.net(x_t, t, c["start"], c["cond"], c["mask"], c["null"], c["pm"])
            return as_epsilon(spec, schedule, x_t, pred, t)

        full["pm"] = mask
        if is_one(scale):
            model_fn = samplers.conditional(denoise, full)
        else:
            model_fn = samplers.guided(denoise, full, full | {"null": ~full["null"]}, scale)
        x0 = run_sampler(spec, model_fn, start.shape, rng_sample, steps)
        cloud = start + x0 if spec.residual else x0
        out = {
            "cloud": goal_clouds.to_world(clouds, cloud),
            "start_cloud": goal_clouds.to_world(clouds, start),
            "point_mask": mask,
        }
        if "goal_depth" in batch and "has_goal" in batch:
            g = goal_clouds.goal_cloud(clouds, batch, s)
            out |= {
                "goal_cloud": goal_clouds.to_world(clouds, g["goal"]),
                "goal_mask": g["goal_mask"],
            }
        return out
