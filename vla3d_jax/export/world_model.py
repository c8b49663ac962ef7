"""The exported world-model loop: the four jitted steps of `vla3d_jax.infer` (localize, imagine,
act, act_goal) serialised with `jax.export` (symbolic batch, cpu / cuda / tpu in one file each),
the parameters as safetensors, the tokenizer and a manifest.

    manifest = export_world_model(wm, "exported_wm/")
    loop = load_exported_world_model("exported_wm/")       # checks files against the manifest
    out = loop.run_loop(scene, ["open <obj> the drawer </obj>"], seed=0)   # same as wm.run_loop

Files: `localize.jaxexport`, `imagine.jaxexport`, `act.jaxexport`, `act_goal.jaxexport`,
`params.safetensors` (keys: parameter paths joined by "/"), `tokenizer.model`, `manifest.json`
(inputs and outputs of each step, the prompt templates, goal-box mode, views, image size, box and
action bounds, sampling settings, JAX version). The host side (prompts, the order of the steps)
is `infer.LoopHost`, shared with the in-process model.
"""

import dataclasses
import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from safetensors.numpy import load_file, save_file

from vla3d_jax import tokens as tk
from vla3d_jax.export.artifact import (
    PLATFORMS,
    ArtifactError,
    _flatten,
    _sha,
    _string_keys,
    export_portable,
    read_manifest,
    unflatten,
)
from vla3d_jax.infer import PROMPTS, SCENE_FIELDS, LoopHost, WorldModel
from vla3d_jax.runtime import write_json

STEPS = ("localize", "imagine", "act", "act_goal")
FILES = {
    **{step: f"{step}.jaxexport" for step in STEPS},
    "params": "params.safetensors",
    "tokenizer": "tokenizer.model",
}
KIND = "world_model"


def input_specs(wm: WorldModel, batch: Any) -> dict[str, tuple]:
    """Per step, the specs of its arrays after `params` for a batch size (int or symbolic)."""
    v = len(wm.views)
    h, w = wm.image_size
    scene = {
        "rgb": jax.ShapeDtypeStruct((batch, v, h, w, 3), jnp.uint8),
        "depth": jax.ShapeDtypeStruct((batch, v, h, w), jnp.float32),
        "K": jax.ShapeDtypeStruct((batch, v, 3, 3), jnp.float32),
        "cam2world": jax.ShapeDtypeStruct((batch, v, 4, 4), jnp.float32),
    }
    length = wm.max_prompt_tokens
    ids = jax.ShapeDtypeStruct((batch, length), jnp.int32)
    mask = jax.ShapeDtypeStruct((batch, length), jnp.bool_)
    seed = jax.ShapeDtypeStruct((), jnp.int32)
    return {
        "localize": (scene, ids, mask),
        "imagine": (scene, ids, mask, ids, mask, seed),
        "act": (scene, ids, mask),
        "act_goal": (scene, scene, ids, mask),
    }


def _pure(wm: WorldModel, fn):
    """`fn(params, ...)` over a pure-dict parameter signature (what the artifact takes)."""
    template = wm.params

    def pure_fn(pure, *args):
        state = jax.tree.map(lambda x: x, template)
        nnx.replace_by_pure_dict(state, pure)
        return fn(state, *args)

    return pure_fn


def _describe(tree: Any) -> list[dict[str, Any]]:
    out = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join(str(k.key if hasattr(k, "key") else k.idx) for k in path)
        shape = ["b" if not isinstance(d, int) else int(d) for d in leaf.shape]
        out.append({"name": name, "shape": shape, "dtype": str(leaf.dtype)})
    return out


def export_world_model(
    wm: WorldModel, out_dir: str | Path, platforms: Sequence[str] = PLATFORMS
) -> dict[str, Any]:
    """Write the artifact into `out_dir` and return its manifest."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pure = _string_keys(nnx.to_pure_dict(wm.params))
    paths, arrays = _flatten(pure)
    param_specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), pure)
    (batch,) = jax.export.symbolic_shape("b")
    specs = input_specs(wm, batch)
    steps = {}
    for name in STEPS:
        fn = jax.jit(_pure(wm, wm.steps[name]))
        exported = export_portable(fn, platforms, param_specs, *specs[name])
        (out / FILES[name]).write_bytes(exported.serialize())
        steps[name] = {
            "inputs": _describe(specs[name]),
            "outputs": _describe(exported.out_avals),
        }
    save_file(arrays, str(out / FILES["params"]))
    (out / FILES["tokenizer"]).write_bytes(wm.tokenizer.to_bytes())
    manifest = {
        "format_version": 1,
        "kind": KIND,
        "jax_version": jax.__version__,
        "platforms": list(platforms),
        "files": {k: {"name": v, "sha256": _sha(out / v)} for k, v in FILES.items()},
        "steps": steps,
        "param_paths": paths,
        "num_params": int(sum(a.size for a in arrays.values())),
        "views": list(wm.views),
        "image_size": list(wm.image_size),
        "scene_fields": list(SCENE_FIELDS),
        "prompt_templates": dict(PROMPTS),
        "max_prompt_tokens": wm.max_prompt_tokens,
        "goal_boxes": wm.goal_boxes,
        "condition": wm.condition,
        "loop": {
            "goal_max_len": wm.cfg.goal_max_len,
            "action_units": wm.cfg.action_units,
            "rgbd_steps": wm.cfg.rgbd_steps,
            "point_steps": wm.cfg.point_steps,
        },
        "tokenizer": {
            "sha256": hashlib.sha256(wm.tokenizer.to_bytes()).hexdigest(),
            "pad_id": int(wm.tokenizer.pad_id),
            "eos_id": int(wm.tokenizer.eos_id),
            "vocab_size": int(wm.tokenizer.vocab_size),
        },
        "box_bounds": dataclasses.asdict(wm.box_bounds),
        "action_bounds": dataclasses.asdict(wm.action_bounds),
        "action_layout": "xyz (m), extrinsic XYZ Euler (rad), gripper opening [0, 1]; absolute",
    }
    write_json(out / "manifest.json", manifest)
    return manifest


class ExportedWorldModel(LoopHost):
    """The loop over an exported artifact (same host API as `infer.WorldModel`)."""

    def __init__(self, directory: str | Path):
        from vla3d_jax.tokenizer import Tokenizer

        d = Path(directory)
        manifest = read_manifest(d)
        if manifest.get("kind") != KIND:
            raise ArtifactError(f"{d}: not a world-model artifact (kind {manifest.get('kind')!r})")
        self.manifest = manifest
        self.exported = {
            name: jax.export.deserialize(bytearray((d / FILES[name]).read_bytes()))
            for name in STEPS
        }
        self.params = unflatten(manifest["param_paths"], load_file(str(d / FILES["params"])))
        bounds = manifest["box_bounds"]
        super().__init__(
            Tokenizer.from_bytes((d / FILES["tokenizer"]).read_bytes()),
            goal_boxes=manifest["goal_boxes"],
            box_bounds=tk.BoxBounds(lo=tuple(bounds["lo"]), hi=tuple(bounds["hi"])),
            views=tuple(manifest["views"]),
            image_size=tuple(manifest["image_size"]),
            max_prompt_tokens=manifest["max_prompt_tokens"],
        )

    def call(self, name: str, *args: Any) -> Any:
        want = self.manifest["steps"][name]["inputs"]
        got = jax.tree_util.tree_flatten_with_path(args)[0]
        for spec, (_, x) in zip(want, got, strict=True):
            shape, dtype = tuple(np.shape(x)), str(np.asarray(x).dtype)
            fits = len(shape) == len(spec["shape"]) and all(
                s == "b" or s == n for s, n in zip(spec["shape"], shape, strict=True)
            )
            if not fits or dtype != spec["dtype"]:
                raise ArtifactError(
                    f"{name} input {spec['name']!r}: {dtype} {list(shape)}, expected "
                    f"{spec['dtype']} {spec['shape']}"
                )
        return self.exported[name].call(self.params, *args)


def load_exported_world_model(directory: str | Path) -> ExportedWorldModel:
    """The loop of an artifact written by `export_world_model` (files checked by hash)."""
    return ExportedWorldModel(directory)
