"""Architecture presets of the diffusion stage ("debug": compiles fast on a CPU; "small": about
four minutes a model on one H100 on 128x128 data) sized for a dataset, and the rebuilding of
configs from a checkpoint's JSON.

Why these sizes for "small": the autoencoder down-samples 4x (not Stable Diffusion's 8x), because
without a perceptual loss an 8x autoencoder blurs the few-pixel objects the goals are about; the
UNet cross-attends at 16x16 and 8x8 only; the point transformer sees 1024 points of one view.
"""

import dataclasses
import typing
from typing import Any

from vla3d_jax.models.diffusion.goal import (
    CloudConfig,
    PointGoalConfig,
    RGBDGoalConfig,
    TextConfig,
)
from vla3d_jax.models.diffusion.point import PointDiffusionConfig
from vla3d_jax.models.diffusion.unet import UNetConfig
from vla3d_jax.models.diffusion.vae import VAEConfig


def vae_config(preset: str, image_size: tuple[int, int], dtype: str) -> VAEConfig:
    """The autoencoder preset. debug: one level, no down-sampling (few layers, so it compiles
    fast on a CPU); small: 4x down-sampling (128x128 images -> 32x32x4 latents), which keeps the
    small objects of the scenes that an 8x autoencoder trained without a perceptual loss blurs."""
    side = image_size[0]
    if preset == "debug":
        return VAEConfig(
            block_out_channels=(16,), layers_per_block=1, norm_groups=8, image_size=side,
            depth_far=4.0, dtype=dtype,
        )  # fmt: skip
    return VAEConfig(
        block_out_channels=(64, 128, 256), layers_per_block=2, norm_groups=32, image_size=side,
        depth_far=4.0, dtype=dtype,
    )  # fmt: skip


def _text(preset: str, vocab_size: int, max_len: int, dtype: str) -> TextConfig:
    sizes = dict(width=32, depth=1, num_heads=2) if preset == "debug" else {}
    return TextConfig(vocab_size=vocab_size, max_len=max_len, dtype=dtype, **sizes)


def rgbd_config(
    cfg: Any, vae: VAEConfig, image_size, vocab_size: int, dtype: str
) -> RGBDGoalConfig:
    text = _text(cfg.model, vocab_size, cfg.loader.max_prompt_tokens, dtype)
    latent = image_size[0] // vae.downsample_factor
    if cfg.model == "debug":
        # One level (cross-attention in the mid block only): as few layers as compile fast.
        unet = UNetConfig(
            block_out_channels=(32,), cross_attention=(False,), attention_heads=(2,),
            layers_per_block=1, norm_groups=8,
        )  # fmt: skip
    else:
        unet = UNetConfig(
            block_out_channels=(128, 256, 256), cross_attention=(False, True, True),
            attention_heads=(4, 8, 8), layers_per_block=2, norm_groups=32,
        )  # fmt: skip
    factor = unet.downsample_factor
    unet = dataclasses.replace(
        unet, in_channels=4 * vae.latent_channels, out_channels=2 * vae.latent_channels,
        cond_image_channels=2 * vae.latent_channels, cross_attention_dim=text.width,
        cond_len=text.max_len, sample_size=max(factor, latent - latent % factor), dtype=dtype,
    )  # fmt: skip
    return RGBDGoalConfig(
        vae=vae, unet=unet, text=text, diffusion=cfg.diffusion, image_size=tuple(image_size)
    )


def point_config(cfg: Any, info: dict, image_size, vocab_size: int, dtype: str) -> PointGoalConfig:
    text = _text(cfg.model, vocab_size, cfg.loader.max_prompt_tokens, dtype)
    if cfg.model == "debug":
        net, points = PointDiffusionConfig(width=32, depth=2, num_heads=2, num_points=64), 64
    else:
        net, points = PointDiffusionConfig(width=384, depth=8, num_heads=6, num_points=1024), 1024
    points = cfg.num_points or points
    net = dataclasses.replace(
        net, cond_dim=text.width, cond_len=text.max_len, num_points=points, dtype=dtype
    )
    bounds = info["config"]["annotate"]["bounds"]
    clouds = CloudConfig(
        num_points=points, bounds_lo=tuple(bounds["lo"]), bounds_hi=tuple(bounds["hi"]),
        table_margin=cfg.table_margin,
    )  # fmt: skip
    return PointGoalConfig(
        net=net, text=text, diffusion=cfg.diffusion, clouds=clouds, image_size=tuple(image_size)
    )


def config_from_dict[T](cls: type[T], data: dict[str, Any]) -> T:
    """Rebuild a (nested) frozen dataclass config from `dataclasses.asdict` JSON."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in data:
            continue
        value, kind = data[field.name], hints[field.name]
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            value = config_from_dict(kind, value)
        elif isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        kwargs[field.name] = value
    return cls(**kwargs)
