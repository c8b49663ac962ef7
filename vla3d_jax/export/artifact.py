"""The exported policy artifact: `jax.export` of the jitted policy step with a symbolic batch
dimension, lowered for cpu, cuda and tpu in one file, plus the parameters (safetensors), the
tokenizer and a JSON manifest. Anything with JAX can run it without our code (see
`examples/run_exported_policy.py`).

    manifest = export_policy(policy, "exported/")
    fn = load_exported("exported/")                     # checks files against the manifest
    actions, valid = fn(obs, ["open the drawer"])       # obs: the env's observation dict

Files: `policy.jaxexport` (serialized `jax.export.Exported`), `params.safetensors` (keys are the
parameter paths joined by "/", listed in `manifest["param_paths"]`),
`tokenizer.model` (SentencePiece), `manifest.json`.
"""

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from safetensors.numpy import load_file, save_file

from vla3d_jax.export.policy import PROMPTS, VLAPolicy
from vla3d_jax.models import t5
from vla3d_jax.runtime import write_json

FORMAT_VERSION = 1
PLATFORMS = ("cpu", "cuda", "tpu")
FILES = {
    "exported": "policy.jaxexport",
    "params": "params.safetensors",
    "tokenizer": "tokenizer.model",
}


class ArtifactError(ValueError):
    """An exported artifact that is incomplete, altered, or called with the wrong inputs."""


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _flatten(tree: Any) -> tuple[list[list], dict[str, np.ndarray]]:
    paths, arrays = [], {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        keys = [k.key if hasattr(k, "key") else k.idx for k in path]
        name = "/".join(map(str, keys))
        paths.append(keys)
        arrays[name] = np.asarray(leaf)
    return paths, arrays


def _string_keys(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {str(k): _string_keys(v) for k, v in tree.items()}
    return tree


def unflatten(paths: Sequence[Sequence], arrays: dict[str, np.ndarray]) -> dict:
    """The nested parameter dict the exported function takes, from the flat safetensors."""
    out: dict = {}
    for keys in paths:
        node = out
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = arrays["/".join(map(str, keys))]
    return out


def input_specs(policy: VLAPolicy, batch: Any) -> tuple[dict, Any, Any]:
    """Specs of (obs, prompt_ids, prompt_mask) for a batch size (int or symbolic)."""
    enc = policy.vcfg.encoder
    h, w = enc.height, enc.width
    obs = {}
    for v in policy.views:
        obs[f"rgb/{v}"] = jax.ShapeDtypeStruct((batch, h, w, 3), jnp.uint8)
        obs[f"depth/{v}"] = jax.ShapeDtypeStruct((batch, h, w), jnp.float32)
        obs[f"K/{v}"] = jax.ShapeDtypeStruct((batch, 3, 3), jnp.float32)
        obs[f"cam2world/{v}"] = jax.ShapeDtypeStruct((batch, 4, 4), jnp.float32)
    length = policy.cfg.max_prompt_tokens
    ids = jax.ShapeDtypeStruct((batch, length), jnp.int32)
    mask = jax.ShapeDtypeStruct((batch, length), jnp.bool_)
    return obs, ids, mask


def _pure_step(policy: VLAPolicy):
    """The step over a pure-dict parameter signature (what the artifact takes)."""
    step = policy.step_fn()
    template = policy.params

    def fn(pure, obs, ids, mask):
        state = jax.tree.map(lambda x: x, template)
        nnx.replace_by_pure_dict(state, pure)
        return step(state, obs, ids, mask)

    return fn


def export_portable(fn, platforms, *specs) -> jax.export.Exported:
    """`jax.export` of the jitted `fn` for `platforms` at `specs`, traced under
    `t5.portable_layouts` (an exported program may not hold layout constraints)."""
    with t5.portable_layouts():
        return jax.export.export(fn, platforms=tuple(platforms))(*specs)


def export_policy(
    policy: VLAPolicy, out_dir: str | Path, platforms: Sequence[str] = PLATFORMS
) -> dict[str, Any]:
    """Write the artifact into `out_dir` and return its manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # jax.export serialises dicts with string keys only (list indices become "0", "1", ...,
    # which nnx.replace_by_pure_dict accepts).
    pure = _string_keys(nnx.to_pure_dict(policy.params))
    paths, arrays = _flatten(pure)
    (batch,) = jax.export.symbolic_shape("b")
    obs, ids, mask = input_specs(policy, batch)
    param_specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), pure)
    exported = export_portable(jax.jit(_pure_step(policy)), platforms, param_specs, obs, ids, mask)
    (out / FILES["exported"]).write_bytes(exported.serialize())
    save_file(arrays, str(out / FILES["params"]))
    (out / FILES["tokenizer"]).write_bytes(policy.tokenizer.to_bytes())

    def spec(name, s):
        return {"name": name, "shape": ["b", *map(int, s.shape[1:])], "dtype": str(s.dtype)}

    manifest = {
        "format_version": FORMAT_VERSION,
        "jax_version": jax.__version__,
        "platforms": list(platforms),
        "files": {k: {"name": v, "sha256": _sha(out / v)} for k, v in FILES.items()},
        "inputs": [spec(k, v) for k, v in obs.items()]
        + [spec("prompt_ids", ids), spec("prompt_mask", mask)],
        "outputs": [
            {"name": "actions", "shape": ["b", policy.cfg.max_units, 7], "dtype": "float32"},
            {"name": "valid", "shape": ["b", policy.cfg.max_units], "dtype": "bool"},
        ],
        "param_paths": paths,
        "num_params": int(sum(a.size for a in arrays.values())),
        "views": list(policy.views),
        "mode": policy.cfg.mode,
        "prompt_template": PROMPTS[policy.cfg.mode],
        "max_prompt_tokens": policy.cfg.max_prompt_tokens,
        "tokenizer": {
            "sha256": hashlib.sha256(policy.tokenizer.to_bytes()).hexdigest(),
            "pad_id": int(policy.tokenizer.pad_id),
            "eos_id": int(policy.tokenizer.eos_id),
            "vocab_size": int(policy.tokenizer.vocab_size),
        },
        "action_bounds": {
            "lo": list(policy.action_bounds.lo),
            "hi": list(policy.action_bounds.hi),
        },
        "dataset_statistics": policy.assets.get("dataset_statistics"),
        "action_layout": "xyz (m), extrinsic XYZ Euler (rad), gripper opening [0, 1]; absolute",
    }
    write_json(out / "manifest.json", manifest)
    return manifest


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest, with every file present and matching its recorded hash."""
    d = Path(directory)
    path = d / "manifest.json"
    if not path.exists():
        raise ArtifactError(f"{d}: no manifest.json; not an exported policy")
    manifest = json.loads(path.read_text())
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"{path}: format_version {manifest.get('format_version')}, expected {FORMAT_VERSION}"
        )
    for key, entry in manifest["files"].items():
        f = d / entry["name"]
        if not f.exists():
            raise ArtifactError(f"{d}: {key} file {entry['name']} is missing")
        if _sha(f) != entry["sha256"]:
            raise ArtifactError(f"{f}: sha256 differs from the manifest: the file was changed")
    return manifest


def check_inputs(manifest: dict[str, Any], arrays: dict[str, Any]) -> int:
    """Raise ArtifactError naming any input with the wrong shape / dtype; return the batch."""
    batch = None
    for spec in manifest["inputs"]:
        name = spec["name"]
        if name not in arrays:
            raise ArtifactError(f"input {name!r} is missing (expected {spec['shape']})")
        x = arrays[name]
        shape = tuple(np.shape(x))
        dtype = str(x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype)
        want = spec["shape"]
        fits = len(shape) == len(want) and all(
            w == "b" or w == s for w, s in zip(want, shape, strict=True)
        )
        if not fits:
            raise ArtifactError(f"input {name!r}: shape {list(shape)}, expected {want}")
        if dtype != spec["dtype"]:
            raise ArtifactError(f"input {name!r}: dtype {dtype}, expected {spec['dtype']}")
        if batch is not None and shape[0] != batch:
            raise ArtifactError(f"input {name!r}: batch {shape[0]}, other inputs have {batch}")
        batch = shape[0]
    return int(batch)


def load_exported(directory: str | Path):
    """A callable `fn(obs, instructions) -> (actions [B, K, 7], valid [B, K])` from an artifact
    (our Tokenizer prepares the prompts; `examples/run_exported_policy.py` shows it without)."""
    from vla3d_jax.tokenizer import Tokenizer

    d = Path(directory)
    manifest = read_manifest(d)
    exported = jax.export.deserialize(bytearray((d / FILES["exported"]).read_bytes()))
    params = unflatten(manifest["param_paths"], load_file(str(d / FILES["params"])))
    tokenizer = Tokenizer.from_bytes((d / FILES["tokenizer"]).read_bytes())

    def fn(obs: dict[str, Any], instructions: Sequence[str]):
        template = manifest["prompt_template"]
        texts = [template.format(instruction=t.rstrip(". ")) for t in instructions]
        ids, mask = tokenizer.encode_batch(texts, manifest["max_prompt_tokens"])
        inputs = {**obs, "prompt_ids": ids, "prompt_mask": mask}
        check_inputs(manifest, inputs)
        obs_in = {k: obs[k] for k in obs if any(s["name"] == k for s in manifest["inputs"])}
        return exported.call(params, obs_in, ids, mask)

    return fn
