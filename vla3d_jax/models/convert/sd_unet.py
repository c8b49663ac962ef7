"""Load a Stable Diffusion (or InstructPix2Pix) UNet from a user's diffusers-layout safetensors,
widening it to the RGB-D goal model's channels.

The file is diffusers' `unet/diffusion_pytorch_model.safetensors` (`conv_in.weight`,
`time_embedding.linear_1.weight`, `down_blocks.1.attentions.0.transformer_blocks.0.attn2.to_k.
weight`, ...). SD 1.x stores `proj_in` / `proj_out` as 1x1 convs and SD 2.x as linears; both
load. With L the checkpoint's latent channels (its `conv_out` rows, 4 for SD), the channel
surgery when the checkpoint is narrower than `UNetConfig` (which must then have out_channels 2L
and cond_image_channels 0 or 2L) is:

* `conv_in`, text-to-image checkpoint (L inputs): its weights go to our input channels [0, L)
  (the noisy RGB latents); the other input channels (noisy depth, initial RGB, initial depth)
  start at zero. InstructPix2Pix checkpoint (2L inputs: noisy, then image): noisy -> [0, L),
  image -> [2L, 3L) (the initial RGB latents); the rest zero. With the new weights zero, the
  widened model's RGB prediction equals the checkpoint's on the same RGB latents.
* `conv_out` L -> 2L outputs: rows [0, L) (RGB) are the checkpoint's. Rows [L, 2L) (depth) are
  zero by default (`extra_out="zero"`: the depth prediction starts at 0 -- the loss of a
  constant predictor of the epsilon target -- and learns from there); `extra_out="copy"` copies
  the RGB rows and bias instead.
* The learned null text token (`UNetConfig.null_text="learned"`) is not in SD checkpoints and
  starts at zero.
"""

import os

import numpy as np
from flax import nnx

from vla3d_jax.models.convert.sd_vae import (
    CheckpointMismatchError,
    Tensors,
    load_into,
    read_safetensors,
)
from vla3d_jax.models.diffusion.unet import UNet, UNetConfig


def _surgery(tensors: Tensors, cfg: UNetConfig, extra_out: str) -> dict:
    """Fix-ups for conv_in / conv_out of a checkpoint narrower than `cfg` (see module doc)."""
    if "conv_out.weight" not in tensors or "conv_in.weight" not in tensors:
        return {}  # reported as missing by load_into
    lat, ckpt_in = tensors["conv_out.weight"].shape[0], tensors["conv_in.weight"].shape[1]
    if (lat, ckpt_in) == (cfg.out_channels, cfg.in_channels):
        return {}
    if cfg.out_channels != 2 * lat or cfg.cond_image_channels not in (0, 2 * lat):
        raise CheckpointMismatchError(
            f"SD UNet: the checkpoint has {ckpt_in} input / {lat} output channels; widening it "
            f"needs UNetConfig.out_channels = {2 * lat} and cond_image_channels 0 or {2 * lat}, "
            f"got {cfg.out_channels} and {cfg.cond_image_channels}"
        )
    if ckpt_in in (lat, cfg.in_channels):
        sources = {0: slice(0, ckpt_in)}  # our first input channel <- checkpoint channels
    elif ckpt_in == 2 * lat and cfg.cond_image_channels == 2 * lat:
        sources = {0: slice(0, lat), 2 * lat: slice(lat, 2 * lat)}
    else:
        raise CheckpointMismatchError(
            f"SD UNet: conv_in.weight has {ckpt_in} input channels; expected {cfg.in_channels}, "
            f"{lat} (text-to-image) or {2 * lat} (InstructPix2Pix, with cond_image_channels > 0)"
        )

    def widen_in(name, w, expected):
        out = np.zeros(expected, np.float32)
        if w.ndim != 4 or w.shape[0] != expected[0] or w.shape[2:] != expected[2:]:
            return w  # the shape check reports it
        for start, src in sources.items():
            out[:, start : start + src.stop - src.start] = w[:, src]
        return out

    def widen_out(name, w, expected):
        if w.shape[1:] != expected[1:]:
            return w
        extra = np.zeros_like(w) if extra_out == "zero" else w
        return np.concatenate([w, extra], axis=0)

    return {"conv_in.weight": widen_in, "conv_out.weight": widen_out, "conv_out.bias": widen_out}


def load_sd_unet(
    source: str | os.PathLike | Tensors, cfg: UNetConfig, *, extra_out: str = "zero"
) -> UNet:
    """A `UNet` for `cfg` with the weights of a diffusers-layout SD / InstructPix2Pix UNet.

    `source`: a .safetensors file (or sharded index), a diffusers `unet/` folder, or a name ->
    array mapping. `extra_out` ("zero" or "copy") initialises the depth output rows when the
    checkpoint predicts RGB latents only; see the module docstring. Parameters are float32.
    """
    if extra_out not in ("zero", "copy"):
        raise ValueError(f"extra_out must be 'zero' or 'copy', got {extra_out!r}")
    tensors = read_safetensors(source)
    surgery = _surgery(tensors, cfg, extra_out)
    new = {}
    if cfg.null_text == "learned" and "null_text_embedding" not in tensors:
        new["null_text_embedding"] = np.zeros((1, cfg.cross_attention_dim), np.float32)
    abstract = nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))
    what = (
        f"SD UNet (block_out_channels={cfg.block_out_channels}, layers_per_block="
        f"{cfg.layers_per_block}, cross_attention_dim={cfg.cross_attention_dim})"
    )
    return load_into(abstract, tensors, what=what, surgery=surgery, new=new)
