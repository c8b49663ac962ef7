"""Load a user's Hugging Face BLIP-2 Q-Former weights (safetensors) into our `QFormer`.

Reads `Blip2ForConditionalGeneration` / `Blip2Model` checkpoints (names `qformer.*`,
`query_tokens`, `language_projection.*`; one file, a directory, or a sharded index) and
standalone `Blip2QFormerModel` files (names without the `qformer.` prefix). Only the query stream
is loaded: the text-side feed-forward (`intermediate.*`, `output.*`), the vision tower and the
language model are reported as skipped. Cross-attention keys / values read the point features,
so where the file's input width differs from `QFormerConfig.encoder_width` they are skipped and
keep their initial values. Any other shape mismatch is an error naming the tensor.
"""

import dataclasses
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from flax.nnx import traversals
from jax.typing import ArrayLike
from safetensors import safe_open

from vla3d_jax.models.qformer import QFormer, QFormerConfig

_LAYER = re.compile(r"encoder\.layer\.(\d+)\.")


@dataclasses.dataclass
class ConversionReport:
    """What a conversion did. Paths are ours, dotted ("layers.0.self_attn.query.kernel")."""

    loaded: dict[str, str] = dataclasses.field(default_factory=dict)  # file name -> our path
    skipped: dict[str, str] = dataclasses.field(default_factory=dict)  # file name -> why
    missing: list[str] = dataclasses.field(default_factory=list)  # our paths left at their init

    def __str__(self) -> str:
        lines = [
            f"loaded {len(self.loaded)} tensors, skipped {len(self.skipped)}, "
            f"{len(self.missing)} parameters left at their initial values"
        ]
        lines += [f"  skipped {name}: {why}" for name, why in sorted(self.skipped.items())]
        lines += [f"  missing {path}" for path in self.missing]
        return "\n".join(lines)


# ---------------------------------------------------------------------------------- reading


def _files(source: Path) -> dict[str, Path]:
    """Tensor name -> safetensors file holding it, for a file, a directory or an index."""
    if source.is_dir():
        index = source / "model.safetensors.index.json"
        if index.exists():
            source = index
        elif (source / "model.safetensors").exists():
            source = source / "model.safetensors"
        else:
            found = sorted(source.glob("*.safetensors"))
            if len(found) != 1:
                raise FileNotFoundError(
                    f"{source}: expected model.safetensors, model.safetensors.index.json or a "
                    f"single *.safetensors file, found {[f.name for f in found]}"
                )
            source = found[0]
    if not source.exists():
        raise FileNotFoundError(f"no such safetensors file or directory: {source}")
    if source.name.endswith(".index.json"):
        weight_map = json.loads(source.read_text()).get("weight_map")
        if not isinstance(weight_map, dict):
            raise ValueError(f"{source}: an index needs a 'weight_map' object")
        return {name: source.parent / file for name, file in weight_map.items()}
    with safe_open(source, framework="numpy") as f:
        return dict.fromkeys(f.keys(), source)


def _names(source: str | os.PathLike | Mapping[str, ArrayLike]) -> list[str]:
    return list(source) if isinstance(source, Mapping) else list(_files(Path(source)))


def _read(source: str | os.PathLike | Mapping[str, ArrayLike], wanted) -> dict[str, np.ndarray]:
    """The arrays in `source` whose names `wanted(name)` accepts (only those are read)."""
    if isinstance(source, Mapping):
        return {k: np.asarray(v) for k, v in source.items() if wanted(k)}
    arrays, by_file = {}, {}
    for name, file in _files(Path(source)).items():
        if wanted(name):
            by_file.setdefault(file, []).append(name)
    for file, names in by_file.items():
        with safe_open(file, framework="numpy") as f:
            arrays.update({name: f.get_tensor(name) for name in names})
    return arrays


# ---------------------------------------------------------------------------------- mapping


def _entries(cfg: QFormerConfig, q: str) -> list[tuple[str, tuple, str]]:
    """(file tensor, our path, kind) for every parameter; kind: "linear" (torch [out, in]
    weight, transposed), "vector", "queries"."""
    out = []

    def linear(hf: str, ours: tuple) -> None:
        out.extend([(f"{hf}.weight", ours + ("kernel",), "linear"),
                    (f"{hf}.bias", ours + ("bias",), "vector")])  # fmt: skip

    def norm(hf: str, ours: tuple) -> None:
        out.extend([(f"{hf}.weight", ours + ("scale",), "vector"),
                    (f"{hf}.bias", ours + ("bias",), "vector")])  # fmt: skip

    out.append(("query_tokens", ("query_tokens",), "queries"))
    norm(f"{q}layernorm", ("input_norm",))
    for i in range(cfg.depth):
        hf, ours = f"{q}encoder.layer.{i}.", ("layers", i)
        blocks = [("attention", "self_attn", "self_norm")]
        if cfg.has_cross_attention(i):
            blocks.append(("crossattention", "cross_attn", "cross_norm"))
        for hf_block, attn, attn_norm in blocks:
            for proj in ("query", "key", "value"):
                linear(f"{hf}{hf_block}.attention.{proj}", ours + (attn, proj))
            linear(f"{hf}{hf_block}.output.dense", ours + (attn, "out"))
            norm(f"{hf}{hf_block}.output.LayerNorm", ours + (attn_norm,))
        linear(f"{hf}intermediate_query.dense", ours + ("mlp_in",))
        linear(f"{hf}output_query.dense", ours + ("mlp_out",))
        norm(f"{hf}output_query.LayerNorm", ours + ("mlp_norm",))
    linear("language_projection", ("proj",))
    return out


def _prefix(names: list[str]) -> str:
    if any(n.startswith("qformer.encoder.layer.") for n in names):
        return "qformer."
    if any(n.startswith("encoder.layer.") for n in names):
        return ""
    raise ValueError(
        "no BLIP-2 Q-Former tensors found: expected names like "
        "'qformer.encoder.layer.0.attention.attention.query.weight'"
    )


def _check_structure(names: list[str], cfg: QFormerConfig, q: str) -> None:
    """The file's number of layers and cross-attention placement must match the config."""
    layers, cross = set(), set()
    for name in names:
        if name.startswith(q) and (m := _LAYER.match(name[len(q) :])):
            layers.add(int(m.group(1)))
            if name[len(q) + m.end() :].startswith("crossattention."):
                cross.add(int(m.group(1)))
    if len(layers) != cfg.depth or max(layers) != cfg.depth - 1:
        raise ValueError(
            f"the file has Q-Former layers {sorted(layers)} but QFormerConfig.depth={cfg.depth}"
        )
    expected = {i for i in range(cfg.depth) if cfg.has_cross_attention(i)}
    if cross != expected:
        raise ValueError(
            f"the file has cross-attention in layers {sorted(cross)}, but "
            f"QFormerConfig.cross_attention_freq={cfg.cross_attention_freq} puts it in "
            f"{sorted(expected)} (BLIP-2 checkpoints use 2)"
        )


def _as_ours(name: str, array: ArrayLike, kind: str, shape: tuple) -> np.ndarray:
    """A file tensor in our layout (float32), after checking its shape against ours."""
    got = tuple(np.shape(array))
    if kind == "linear":
        want, ok = shape[::-1], got == shape[::-1]
    elif kind == "queries":
        want, ok = (1,) + shape, got in ((1,) + shape, shape)
    else:
        want, ok = shape, got == shape
    if not ok:
        raise ValueError(f"{name}: expected shape {want} (from the QFormerConfig), got {got}")
    array = np.asarray(array, np.float32)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: holds non-finite values")
    return array.T if kind == "linear" else array.reshape(shape)


def convert_blip2_qformer(
    source: str | os.PathLike | Mapping[str, ArrayLike],
    cfg: QFormerConfig,
    load_projection: bool = True,
) -> tuple[dict[tuple, np.ndarray], ConversionReport]:
    """Our parameters (flat: path tuple -> float32 array) from a BLIP-2 checkpoint, and a report.

    `source` is a safetensors file, a checkpoint directory, a `*.index.json`, or a dict of
    arrays with the Hugging Face names. `load_projection=False` leaves `language_projection`
    (whose output width is the checkpoint's LLM width) unloaded.
    """
    names = _names(source)
    q = _prefix(names)

    def wanted(name: str) -> bool:  # the Q-Former's own tensors; nothing else is read
        if q:
            return name.startswith((q, "query_tokens", "language_projection."))
        return not name.startswith(("vision_model.", "language_model."))

    arrays = _read(source, wanted)
    _check_structure(names, cfg, q)

    abstract = nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))
    shapes = traversals.flatten_mapping(
        jax.tree.map(lambda x: tuple(x.shape), nnx.to_pure_dict(nnx.state(abstract, nnx.Param)))
    )
    params, report = {}, ConversionReport()
    for name, path, kind in _entries(cfg, q):
        if name not in arrays and name.startswith(f"{q}layernorm."):
            name = name.replace("layernorm.", "embeddings.layernorm.")  # InstructBLIP-style
        if name not in arrays:
            continue
        if path[0] == "proj" and not load_projection:
            report.skipped[name] = "load_projection=False"
            continue
        if path[2:3] == ("cross_attn",) and path[3] in ("key", "value"):
            width = np.shape(arrays.get(name.rsplit(".", 1)[0] + ".weight", ()))[1:]
            if width and width[0] != cfg.encoder_width:
                report.skipped[name] = (
                    f"cross-attention key/value input width {width[0]} != "
                    f"QFormerConfig.encoder_width={cfg.encoder_width}"
                )
                continue
        params[path] = _as_ours(name, arrays[name], kind, shapes[path])
        report.loaded[name] = ".".join(map(str, path))
    report.missing = [".".join(map(str, p)) for p in shapes if p not in params]

    mapped = set(report.loaded) | set(report.skipped)
    others: dict[str, int] = {}
    for name in names:
        if name in mapped:
            continue
        if wanted(name):
            report.skipped[name] = "text side of the Q-Former, unused by the query stream"
        else:
            group = name.split(".", 1)[0] + ".*"
            others[group] = others.get(group, 0) + 1
    for group, count in others.items():
        report.skipped[group] = f"not part of the Q-Former ({count} tensors)"
    return params, report


def load_blip2_qformer(
    model: QFormer,
    source: str | os.PathLike | Mapping[str, ArrayLike],
    load_projection: bool = True,
) -> ConversionReport:
    """Load a BLIP-2 Q-Former checkpoint into `model` in place; see `convert_blip2_qformer`."""
    params, report = convert_blip2_qformer(source, model.cfg, load_projection)
    state = nnx.state(model, nnx.Param)
    flat = traversals.flatten_mapping(nnx.to_pure_dict(state))
    flat.update({path: jnp.asarray(array) for path, array in params.items()})
    nnx.replace_by_pure_dict(state, traversals.unflatten_mapping(flat))
    nnx.update(model, state)
    return report
