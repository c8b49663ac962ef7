"""Load a Stable Diffusion autoencoder from a user's diffusers-layout safetensors.

The file is diffusers' `vae/diffusion_pytorch_model.safetensors` (names such as
`encoder.down_blocks.0.resnets.0.conv1.weight`). Torch conv weights [O, I, kH, kW] become our
[kH, kW, I, O]; linear weights [out, in] become [in, out]. The mid-block attention may be stored
under the names of older diffusers (`query` / `key` / `value` / `proj_attn`) and as 1x1 convs
[C, C, 1, 1]; both load. The helpers here (reading files, mapping names, the missing /
unexpected / mis-shaped report) are shared with `sd_unet`.
"""

import json
import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vla3d_jax.models.diffusion.vae import AutoencoderKL, VAEConfig

Tensors = Mapping[str, np.ndarray]
# A fix-up for one checkpoint tensor: (name, torch-layout array, expected torch shape) -> array.
Surgery = Callable[[str, np.ndarray, tuple[int, ...]], np.ndarray]

# Our module names that differ from diffusers' (on dotted names, with their dots).
_ALIASES = (
    (".to_out.", ".to_out.0."),
    (".ff.proj.", ".ff.net.0.proj."),
    (".ff.out.", ".ff.net.2."),
)
# Attention names of older diffusers checkpoints -> current ones.
_DEPRECATED = (("query", "to_q"), ("key", "to_k"), ("value", "to_v"), ("proj_attn", "to_out.0"))
_FOREIGN_PREFIXES = ("first_stage_model.", "model.diffusion_model.", "cond_stage_model.")
_SHOW = 12  # names listed per kind of problem in an error message


class CheckpointMismatchError(ValueError):
    """The checkpoint's tensors do not match the model the config describes."""


def read_safetensors(source: str | os.PathLike | Tensors) -> dict[str, np.ndarray]:
    """Tensors from a .safetensors file, a sharded checkpoint's `.index.json`, a diffusers model
    folder holding `diffusion_pytorch_model.safetensors` (or its index), or a ready mapping."""
    if isinstance(source, Mapping):
        return {str(k): np.asarray(v) for k, v in source.items()}
    from safetensors.numpy import load_file

    path = Path(source)
    if path.is_dir():
        for name in (
            "diffusion_pytorch_model.safetensors",
            "diffusion_pytorch_model.safetensors.index.json",
        ):
            if (path / name).exists():
                return read_safetensors(path / name)
        raise FileNotFoundError(
            f"{path} holds no diffusion_pytorch_model.safetensors (or its index)"
        )
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    if path.name.endswith(".json"):
        weight_map = json.loads(path.read_text())["weight_map"]
        tensors = {}
        for shard in sorted(set(weight_map.values())):
            tensors.update(load_file(path.parent / shard))
        return tensors
    if path.suffix != ".safetensors":
        raise ValueError(f"{path}: expected a .safetensors file (torch pickles are not read)")
    return load_file(path)


def diffusers_name(path: tuple) -> str:
    """Our parameter path, e.g. ('encoder', 'mid_block', 'attentions', 0, 'to_out', 'kernel'),
    -> the diffusers tensor name 'encoder.mid_block.attentions.0.to_out.0.weight'."""
    *parts, leaf = map(str, path)
    name = "." + ".".join([*parts, {"kernel": "weight", "scale": "weight"}.get(leaf, leaf)])
    for ours, theirs in _ALIASES:
        name = name.replace(ours, theirs)
    return name[1:]


def torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    """The torch layout of one of our parameter shapes (HWIO conv, [in, out] linear)."""
    if len(shape) == 4:
        return (shape[3], shape[2], shape[0], shape[1])
    return tuple(reversed(shape)) if len(shape) == 2 else tuple(shape)


def from_torch(value: np.ndarray, ours: tuple[int, ...]) -> np.ndarray:
    """A torch-layout tensor -> our layout, given our parameter shape (to tell linears stored as
    1x1 convs). Shapes that cannot be ours are returned as they are, for the shape check."""
    value = np.asarray(value)
    if len(ours) == 2 and value.ndim == 4 and value.shape[2:] == (1, 1):
        value = value[:, :, 0, 0]  # a 1x1 conv standing in for a linear
    if len(ours) == 4 and value.ndim == 4:
        return value.transpose(2, 3, 1, 0)
    if len(ours) == 2 and value.ndim == 2:
        return value.T
    return value


def _listing(what: str, items: list[str]) -> str:
    shown = "\n    ".join(items[:_SHOW])
    more = f"\n    ... and {len(items) - _SHOW} more" if len(items) > _SHOW else ""
    return f"\n  {len(items)} {what}:\n    {shown}{more}"


def load_into(
    abstract: nnx.Module,
    tensors: Tensors,
    *,
    what: str,
    surgery: Mapping[str, Surgery] | None = None,
    new: Mapping[str, np.ndarray] | None = None,
) -> nnx.Module:
    """Fill the parameters of `abstract` (from `nnx.eval_shape`) from diffusers-named `tensors`.

    `surgery` fixes up named tensors (e.g. widened input channels) before the shape check; `new`
    gives values for parameters that such checkpoints never hold, by diffusers-style name. Raises
    CheckpointMismatchError listing every missing, unexpected and mis-shaped tensor.
    """
    for prefix in _FOREIGN_PREFIXES:
        if any(k.startswith(prefix) for k in tensors):
            raise CheckpointMismatchError(
                f"{what}: tensor names start with {prefix!r}, the original (LDM) single-file "
                "layout; convert it to the diffusers layout first (diffusers' "
                "convert_original_stable_diffusion_to_diffusers.py), then load its folder"
            )
    surgery, new = dict(surgery or {}), dict(new or {})
    graphdef, state = nnx.split(abstract)
    flat = dict(nnx.to_flat_state(state))
    values, missing, shaped, used = {}, [], [], set()
    for path, var in flat.items():
        name, shape = diffusers_name(path), tuple(var.shape)
        if name not in tensors:
            if name in new:
                values[path] = np.asarray(new[name], np.float32)
            else:
                missing.append(f"{name} {torch_shape(shape)}")
            continue
        used.add(name)
        raw = np.asarray(tensors[name])
        if name in surgery:
            raw = surgery[name](name, raw, torch_shape(shape))
        value = from_torch(raw, shape)
        if value.shape != shape:
            shaped.append(f"{name}: checkpoint {tuple(raw.shape)}, expected {torch_shape(shape)}")
            continue
        if not np.issubdtype(value.dtype, np.floating):
            shaped.append(f"{name}: checkpoint dtype {value.dtype}, expected floating point")
            continue
        values[path] = value.astype(np.float32)
    unexpected = sorted(set(tensors) - used)
    if missing or unexpected or shaped:
        msg = f"{what}: the checkpoint does not match the model"
        msg += _listing("missing tensors (torch shapes)", missing) if missing else ""
        msg += _listing("unexpected tensors", unexpected) if unexpected else ""
        msg += _listing("mis-shaped tensors", shaped) if shaped else ""
        raise CheckpointMismatchError(msg)
    for path, var in flat.items():
        flat[path] = var.replace(jnp.asarray(values[path], var.dtype))
    return nnx.merge(graphdef, nnx.from_flat_state(flat))


def _rename_deprecated(tensors: Tensors) -> dict[str, np.ndarray]:
    """Old diffusers names of the autoencoder attention (`...attentions.0.query.weight`) -> new."""
    out = {}
    for name, value in tensors.items():
        for old, new in _DEPRECATED:
            name = re.sub(rf"(\.attentions\.\d+)\.{old}\.(weight|bias)$", rf"\1.{new}.\2", name)
        if name in out:
            raise CheckpointMismatchError(f"SD VAE: {name} appears under both its old and new name")
        out[name] = value
    return out


def load_sd_vae(source: str | os.PathLike | Tensors, cfg: VAEConfig) -> AutoencoderKL:
    """An `AutoencoderKL` for `cfg` with the weights of a diffusers-layout SD autoencoder.

    `source`: a .safetensors file, a diffusers `vae/` folder, or a name -> array mapping.
    The parameters are float32 whatever the file holds; compute follows `cfg.dtype`.
    """
    tensors = _rename_deprecated(read_safetensors(source))
    abstract = nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))
    what = (
        f"SD VAE (block_out_channels={cfg.block_out_channels}, layers_per_block="
        f"{cfg.layers_per_block}, latent_channels={cfg.latent_channels})"
    )
    return load_into(abstract, tensors, what=what)


def to_diffusers(model: nnx.Module) -> dict[str, np.ndarray]:
    """Our parameters as diffusers-named float32 torch-layout arrays (for `safetensors` export)."""
    out = {}
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        value = np.asarray(jax.device_get(var.get_value()))
        if value.ndim == 4:
            value = value.transpose(3, 2, 0, 1)
        elif value.ndim == 2:
            value = value.T
        out[diffusers_name(path)] = np.ascontiguousarray(value, np.float32)
    return out
