"""Load a user's Hugging Face FlanT5 / T5 v1.1 checkpoint (`model.safetensors` + `config.json`)
into our `t5.T5` parameters, and grow the vocabulary for the interaction tokens.

    cfg = config_from_hf("flan-t5-xl/config.json")
    params = load_t5("flan-t5-xl/model.safetensors", cfg)
    params = resize_vocab(params, tokenizer.vocab_size)
    cfg = dataclasses.replace(cfg, vocab_size=tokenizer.vocab_size)
    model = nnx.merge(nnx.graphdef(nnx.eval_shape(lambda: cfg.create(nnx.Rngs(0)))), params)

Parameters come back as a pure nested dict of float32 numpy arrays, the layout of
`nnx.to_pure_dict(nnx.state(model))`. torch Linear weights are [out, in]; our kernels [in, out].
"""

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from safetensors import safe_open

from vla3d_jax.models.t5 import T5Config

# Tensors HF checkpoints may carry that we do not load: the embed_tokens copies are tied to
# `shared` (checked equal), and this stray bias is in HF's keys_to_ignore_on_load_unexpected.
_TIED = ("encoder.embed_tokens.weight", "decoder.embed_tokens.weight")
_IGNORED = ("decoder.block.0.layer.1.EncDecAttention.relative_attention_bias.weight",)


class CheckpointError(ValueError):
    """A checkpoint that does not match the config: names the tensors at fault."""


def expected_tensors(cfg: T5Config) -> dict[str, tuple[tuple[Any, ...], bool, tuple[int, ...]]]:
    """HF tensor name -> (our parameter path, transpose?, HF shape) for every tensor we load."""
    d, inner, f, v = cfg.d_model, cfg.num_heads * cfg.d_kv, cfg.d_ff, cfg.vocab_size
    out: dict[str, tuple[tuple[Any, ...], bool, tuple[int, ...]]] = {
        "shared.weight": (("shared", "embedding"), False, (v, d)),
        "lm_head.weight": (("lm_head", "kernel"), True, (v, d)),
    }
    rel = "block.0.layer.0.SelfAttention.relative_attention_bias.weight"
    for stack, layers in (("encoder", cfg.num_encoder_layers), ("decoder", cfg.num_decoder_layers)):
        nb = (cfg.relative_attention_num_buckets, cfg.num_heads)
        out[f"{stack}.{rel}"] = ((stack, "rel_bias", "embedding"), False, nb)
        out[f"{stack}.final_layer_norm.weight"] = ((stack, "final_norm", "scale"), False, (d,))
        if stack == "encoder":
            parts = [("SelfAttention", "attn", "attn_norm"), ("DenseReluDense", "mlp", "mlp_norm")]
        else:
            parts = [
                ("SelfAttention", "self_attn", "self_norm"),
                ("EncDecAttention", "cross_attn", "cross_norm"),
                ("DenseReluDense", "mlp", "mlp_norm"),
            ]
        for i in range(layers):
            for j, (hf, ours, norm) in enumerate(parts):
                pre, path = f"{stack}.block.{i}.layer.{j}", (stack, "blocks", i)
                out[f"{pre}.layer_norm.weight"] = ((*path, norm, "scale"), False, (d,))
                if hf == "DenseReluDense":
                    shapes = {"wi_0": (f, d), "wi_1": (f, d), "wo": (d, f)}
                else:
                    shapes = {"q": (inner, d), "k": (inner, d), "v": (inner, d), "o": (d, inner)}
                for name, shape in shapes.items():
                    out[f"{pre}.{hf}.{name}.weight"] = ((*path, ours, name, "kernel"), True, shape)
    return out


def hf_to_params(tensors: Mapping[str, np.ndarray], cfg: T5Config) -> dict:
    """HF-named tensors -> our pure parameter dict (float32). Raises CheckpointError naming any
    missing, unexpected or mis-shaped tensor."""
    expected = expected_tensors(cfg)
    names = set(tensors)
    missing = sorted(set(expected) - names)
    unexpected = sorted(names - set(expected) - set(_TIED) - set(_IGNORED))
    if missing or unexpected:
        raise CheckpointError(
            f"checkpoint does not match the T5 config ({cfg.num_encoder_layers}+"
            f"{cfg.num_decoder_layers} layers): missing {_few(missing)}; "
            f"unexpected {_few(unexpected)}"
        )
    params: dict = {}
    for name, (path, transpose, shape) in expected.items():
        value = np.asarray(tensors[name])
        if value.shape != shape:
            hint = ""
            if name in ("shared.weight", "lm_head.weight") and value.shape[1:] == shape[1:]:
                hint = (
                    f" (load with vocab_size={value.shape[0]}, the checkpoint's, then call "
                    f"resize_vocab)"
                )
            raise CheckpointError(
                f"tensor {name!r} has shape {value.shape}, expected {shape}{hint}"
            )
        if not jnp.issubdtype(value.dtype, jnp.floating):  # bfloat16 included
            raise CheckpointError(f"tensor {name!r} has dtype {value.dtype}, expected a float")
        value = value.astype(np.float32)
        _put(params, path, np.ascontiguousarray(value.T) if transpose else value)
    shared = params["shared"]["embedding"]
    for name in _TIED:
        if name in tensors and not np.array_equal(np.asarray(tensors[name], np.float32), shared):
            raise CheckpointError(f"tensor {name!r} differs from 'shared.weight'; T5 ties them")
    return params


def load_t5(path: str | os.PathLike, cfg: T5Config) -> dict:
    """Read an HF `model.safetensors` (float32 / float16 / bfloat16) into our parameter dict."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no safetensors checkpoint at {path}")
    with safe_open(str(path), framework="numpy") as f:
        try:
            return hf_to_params(_Lazy(f), cfg)
        except CheckpointError as err:
            raise CheckpointError(f"{path}: {err}") from None


class _Lazy(Mapping):
    """The tensors of an open safetensors file, read one at a time (peak memory: one tensor)."""

    def __init__(self, handle):
        self.handle, self.names = handle, list(handle.keys())

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise KeyError(name)
        return self.handle.get_tensor(name)

    def __iter__(self):
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.names)


def config_from_hf(config: str | os.PathLike | Mapping[str, Any], **overrides) -> T5Config:
    """A T5Config from an HF `config.json` (path or dict); `overrides` set e.g. dtype."""
    if not isinstance(config, Mapping):
        config = json.loads(Path(config).read_text())
    if config.get("feed_forward_proj", "relu") not in ("gated-gelu", "gated-gelu_new"):
        raise ValueError(
            f"feed_forward_proj={config.get('feed_forward_proj')!r}: only T5 v1.1 / FlanT5 "
            f"('gated-gelu') checkpoints are supported"
        )
    if config.get("tie_word_embeddings", True):
        raise ValueError(
            "tie_word_embeddings is true: only untied (T5 v1.1 / FlanT5) checkpoints are supported"
        )
    if config.get("layer_norm_epsilon", 1e-6) != 1e-6:
        raise ValueError(
            f"layer_norm_epsilon={config['layer_norm_epsilon']}: only 1e-6 is supported"
        )
    fields = dict(
        vocab_size=config["vocab_size"],
        d_model=config["d_model"],
        d_kv=config["d_kv"],
        num_heads=config["num_heads"],
        d_ff=config["d_ff"],
        num_encoder_layers=config["num_layers"],
        num_decoder_layers=config.get("num_decoder_layers") or config["num_layers"],
        relative_attention_num_buckets=config.get("relative_attention_num_buckets", 32),
        relative_attention_max_distance=config.get("relative_attention_max_distance", 128),
        dropout_rate=config.get("dropout_rate", 0.1),
        pad_id=config.get("pad_token_id", 0),
        eos_id=config.get("eos_token_id", 1),
        decoder_start_id=config.get("decoder_start_token_id", 0),
    )
    return T5Config(**{**fields, **overrides})


def resize_vocab(params: Mapping, new_vocab: int) -> dict:
    """Grow `shared` and `lm_head` to `new_vocab` rows for added tokens, as HF
    `resize_token_embeddings` does for both the input and the (untied) output embedding.

    New rows are the mean of the old rows. (HF's default, `mean_resizing=True`, samples them from
    a normal with the old rows' mean and 1e-9 times their covariance, i.e. the mean up to noise of
    order 1e-4.) Returns a new dict; the input is not modified. Shrinking is refused.
    """
    shared = np.asarray(params["shared"]["embedding"])
    kernel = np.asarray(params["lm_head"]["kernel"])  # [D, V]
    old = shared.shape[0]
    if kernel.shape[1] != old:
        raise ValueError(f"shared has {old} rows but lm_head.kernel {kernel.shape[1]} columns")
    if not isinstance(new_vocab, int) or new_vocab < old:
        raise ValueError(f"new_vocab must be an int >= the current {old}, got {new_vocab!r}")
    extra = new_vocab - old
    shared = np.concatenate([shared, np.repeat(shared.mean(0, keepdims=True), extra, 0)], 0)
    kernel = np.concatenate([kernel, np.repeat(kernel.mean(1, keepdims=True), extra, 1)], 1)
    out = dict(params)
    out["shared"] = {**params["shared"], "embedding": shared}
    out["lm_head"] = {**params["lm_head"], "kernel": kernel}
    return out


def _put(tree: dict, path: tuple[Any, ...], value: np.ndarray) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def _few(names: list[str], n: int = 6) -> str:
    if not names:
        return "none"
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(map(repr, names[:n])) + more
