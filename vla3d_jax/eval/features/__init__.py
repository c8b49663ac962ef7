"""Feature-network metrics: FID (Inception-v3), CLIP similarity (ViT-B/32) and P-FID (PointNet++).

The networks load weights only from a safetensors file the user supplies (no downloads): see each
module for the tensor naming it reads (`inception`: torchvision / pytorch-fid, `clip`: OpenAI CLIP
or Hugging Face `CLIPModel`, `pointnet2`: Point-E / yanx27 `pointnet2_cls_ssg`). Without a
weights file, `fid`, `clip_similarity` and `p_fid` return a `FeatureMetric` whose `value` is None
and whose `reason` says so, never a number.

Shared here: reading a checkpoint, filling a model's variables from torch-named tensors through a
`Layout` (and the reverse, to write one), and the pure jitted apply of a model.
"""

import dataclasses
import functools
import os
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import nnx, traverse_util
from jax.typing import ArrayLike

from vla3d_jax.eval.frechet import FeatureStats, frechet_distance, frechet_distance_from_stats

# torch tensor name -> (path of the variable in `nnx.to_pure_dict(nnx.state(model))`, transform).
# Transforms map the torch layout to ours: "copy", "linear" ([out, in] -> [in, out]), "conv"
# ([out, in, kh, kw] -> [kh, kw, in, out]) and "conv1x1" (a [out, in, 1, 1] conv kept as a dense
# [in, out] kernel).
Layout = dict[str, tuple[tuple[Any, ...], str]]

_TO_OURS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "copy": lambda t: t,
    "linear": lambda t: t.T,
    "conv": lambda t: t.transpose(2, 3, 1, 0),
    "conv1x1": lambda t: t.reshape(t.shape[:2]).T if t.ndim == 4 and t.shape[2:] == (1, 1) else t,
}
_TO_TORCH: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "copy": lambda t: t,
    "linear": lambda t: t.T,
    "conv": lambda t: t.transpose(3, 2, 0, 1),
    "conv1x1": lambda t: t.T[:, :, None, None],
}
# Our variable names -> torch's (nnx.Conv / Linear / BatchNorm / LayerNorm / Embed leaves).
_TORCH_LEAF = {"kernel": "weight", "scale": "weight", "embedding": "weight"}
_TORCH_LEAF |= {"mean": "running_mean", "var": "running_var"}
NO_WEIGHTS = "not computed: no weights supplied"


class WeightsError(ValueError):
    """A weights file that does not match the network: names the file and the tensors at fault."""


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All tensors of a safetensors file as numpy arrays."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"weights file {str(path)!r} does not exist")
    from safetensors.numpy import load_file

    try:
        return load_file(path)
    except Exception as err:  # noqa: BLE001 - re-raised with the file named
        raise WeightsError(f"{str(path)!r} is not a readable safetensors file: {err}") from err


def _few(names: Iterable[str], limit: int = 6) -> str:
    names = sorted(names)
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more if names else "none"


def derived_layout(model: nnx.Module, rename: Mapping[str, str] | None = None) -> Layout:
    """A layout from attribute names that mirror the torch module names.

    Each variable path joins with "." and its leaf takes torch's name (kernel / scale -> weight,
    mean / var -> running_mean / running_var). Kernels are "conv" when 4-D, else "linear";
    `rename` replaces name suffixes (ours -> torch's).
    """
    layout = {}
    flat = traverse_util.flatten_dict(nnx.to_pure_dict(nnx.state(model)))
    for path, value in flat.items():
        *prefix, leaf = map(str, path)
        name = ".".join([*prefix, _TORCH_LEAF.get(leaf, leaf)])
        kind = ("conv" if len(value.shape) == 4 else "linear") if leaf == "kernel" else "copy"
        for ours, theirs in (rename or {}).items():
            if name.endswith(ours):
                name = name[: -len(ours)] + theirs
        layout[name] = (path, kind)
    return layout


def load_layout(
    model: nnx.Module,
    layout: Layout,
    tensors: Mapping[str, np.ndarray],
    source: str,
    ignore: Callable[[str], bool] = lambda name: False,
) -> None:
    """Set every variable of `model` (concrete or from `nnx.eval_shape`) from `tensors`, in place.

    Raises WeightsError naming `source` and the missing, unexpected (not in `layout` and not
    `ignore`d) or mis-shaped tensors. Values are stored as float32.
    """
    state = nnx.state(model)
    flat = traverse_util.flatten_dict(nnx.to_pure_dict(state))
    uncovered = set(flat) - {path for path, _ in layout.values()}
    if uncovered:  # a bug in the layout, not in the file
        raise RuntimeError(f"layout leaves model variables unset: {sorted(uncovered)[:4]}")
    missing = set(layout) - set(tensors)
    unexpected = {k for k in tensors if k not in layout and not ignore(k)}
    if missing or unexpected:
        raise WeightsError(
            f"{source}: tensors do not match the network config: missing {_few(missing)}; "
            f"unexpected {_few(unexpected)}"
        )
    values = {}
    for name, (path, kind) in layout.items():
        value = _TO_OURS[kind](np.asarray(tensors[name], np.float32))
        if value.shape != tuple(flat[path].shape):
            torch_shape = _TO_TORCH[kind](np.empty(flat[path].shape, np.uint8)).shape
            raise WeightsError(
                f"{source}: tensor {name!r} has shape {tuple(tensors[name].shape)}, the config "
                f"expects {torch_shape}"
            )
        values[path] = value
    nnx.replace_by_pure_dict(state, traverse_util.unflatten_dict(values))
    nnx.update(model, state)


def export_layout(model: nnx.Module, layout: Layout) -> dict[str, np.ndarray]:
    """The model's variables as torch-named, torch-layout float32 tensors (inverse of loading)."""
    flat = traverse_util.flatten_dict(nnx.to_pure_dict(nnx.state(model)))
    return {
        name: np.array(_TO_TORCH[kind](np.asarray(flat[path], np.float32)), order="C")
        for name, (path, kind) in layout.items()
    }


def save_safetensors(tensors: Mapping[str, np.ndarray], path: str | os.PathLike) -> None:
    """Write numpy tensors (made C-contiguous: safetensors writes raw buffers) to a file."""
    from safetensors.numpy import save_file

    save_file({k: np.array(v, order="C") for k, v in tensors.items()}, str(path))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _apply(graphdef: nnx.GraphDef, method: str, state: Any, *inputs: Any) -> Any:
    return getattr(nnx.merge(graphdef, state), method)(*inputs)


def pure_apply(model: nnx.Module, method: str = "__call__") -> tuple[Callable[..., Any], Any]:
    """(jitted fn(state, *inputs), state): split outside jit, merge inside plain `jax.jit`.

    The graph definition is a static argument, so models of one config share compiled code.
    """
    graphdef, state = nnx.split(model)
    return functools.partial(_apply, graphdef, method), state


def host_init(build: Callable[[], nnx.Module], rngs: nnx.Rngs) -> nnx.Module:
    """Build a module abstractly and fill it from a numpy generator seeded by `rngs`.

    Feature networks are only ever used with loaded weights; random ones serve tests, and drawing
    them on the host avoids compiling one random-number kernel per parameter shape. Kernels are
    He-normal over their fan-in, scales and variances 1, biases and means 0, other parameters
    (embeddings) N(0, 0.02^2).
    """
    model = nnx.eval_shape(build)
    seed = np.asarray(jax.random.key_data(rngs.params())).ravel()
    gen = np.random.default_rng(seed.astype(np.uint64).tolist())
    state = nnx.state(model)
    flat = traverse_util.flatten_dict(nnx.to_pure_dict(state))
    values = {}
    for path, leaf in flat.items():
        shape, name = tuple(leaf.shape), path[-1]
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            value = gen.normal(0.0, np.sqrt(2.0 / fan_in), shape)
        elif name in ("scale", "var"):
            value = np.ones(shape)
        elif name in ("bias", "mean"):
            value = np.zeros(shape)
        else:
            value = gen.normal(0.0, 0.02, shape)
        values[path] = np.asarray(value, leaf.dtype)
    nnx.replace_by_pure_dict(state, traverse_util.unflatten_dict(values))
    nnx.update(model, state)
    return model


def batched(fn: Callable[[jax.Array], jax.Array], x: ArrayLike, batch_size: int) -> np.ndarray:
    """Apply `fn` to `x` [N, ...] in slices of `batch_size` (the last one padded, then cut)."""
    x = np.asarray(x)
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    out = []
    for start in range(0, len(x), batch_size):
        part = x[start : start + batch_size]
        pad = batch_size - len(part)
        if pad:  # one shape for every call: a single compile
            part = np.concatenate([part, np.repeat(part[-1:], pad, axis=0)])
        out.append(np.asarray(fn(part))[: batch_size - pad])
    return np.concatenate(out)


@dataclasses.dataclass(frozen=True)
class FeatureMetric:
    """A feature-network metric: `value`, or None with the `reason` it was not computed."""

    name: str  # "FID", "CLIP similarity" or "P-FID"
    value: float | None
    reason: str | None = None
    num_samples: tuple[int, ...] = ()  # samples on each side (one entry if given (mu, sigma))

    def __float__(self) -> float:
        if self.value is None:
            raise ValueError(f"{self.name} {self.reason}")
        return self.value


def frechet_metric(
    name: str,
    extract: Callable[[jax.Array], jax.Array],
    samples: ArrayLike,
    reference: Any,
    batch_size: int,
) -> FeatureMetric:
    """Fréchet distance between the features of `samples` and a reference: samples of the same
    kind, `FeatureStats`, or a (mu, sigma) pair as `FeatureStats.load` reads it."""
    ours = FeatureStats.from_features(batched(extract, samples, batch_size))
    if isinstance(reference, tuple) and len(reference) == 2:
        value = frechet_distance(ours.mean, ours.covariance, *reference)
        return FeatureMetric(name, value, None, (ours.count,))
    if not isinstance(reference, FeatureStats):
        reference = FeatureStats.from_features(batched(extract, reference, batch_size))
    value = frechet_distance_from_stats(ours, reference)
    return FeatureMetric(name, value, None, (ours.count, reference.count))


def fid(
    images: ArrayLike,
    reference: Any,
    weights_path: str | os.PathLike | None = None,
    cfg: Any = None,
    batch_size: int = 50,
) -> FeatureMetric:
    """FID between images [N, H, W, 3] in [0, 1] and a reference: images, `FeatureStats`, or a
    (mu, sigma) pair (e.g. pytorch-fid's .npz through `FeatureStats.load`).

    weights_path: Inception-v3 safetensors in pytorch-fid / torchvision naming (see `inception`).
    """
    from vla3d_jax.eval.features import inception

    return inception.fid(images, reference, weights_path, cfg, batch_size)


def clip_similarity(
    images: ArrayLike,
    others: ArrayLike,
    weights_path: str | os.PathLike | None = None,
    cfg: Any = None,
    batch_size: int = 64,
) -> FeatureMetric:
    """Mean cosine similarity of CLIP embeddings of paired images [N, H, W, 3] in [0, 1], or of
    images and tokenised texts when `others` is int token ids [N, L] (see `clip`)."""
    from vla3d_jax.eval.features import clip

    return clip.clip_similarity(images, others, weights_path, cfg, batch_size)


def p_fid(
    clouds: ArrayLike,
    reference: Any,
    weights_path: str | os.PathLike | None = None,
    cfg: Any = None,
    batch_size: int = 32,
) -> FeatureMetric:
    """P-FID between clouds [N, P, 3] and a reference: clouds, `FeatureStats`, or (mu, sigma).

    weights_path: PointNet++ safetensors in `pointnet2_cls_ssg` naming (see `pointnet2`).
    """
    from vla3d_jax.eval.features import pointnet2

    return pointnet2.p_fid(clouds, reference, weights_path, cfg, batch_size)
