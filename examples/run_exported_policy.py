"""Run an exported vla3d-jax policy with JAX, NumPy, safetensors and SentencePiece only (this file
imports nothing from vla3d_jax, so it shows what another application needs).

    python examples/run_exported_policy.py exported/ --instruction "open the drawer"

Without `--obs FILE.npz` it feeds one random observation of the right shapes (a smoke test);
with it, the npz must hold the manifest's input names (`rgb/front`, `depth/front`, ...).
"""

import argparse
import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import sentencepiece as spm
from safetensors.numpy import load_file


def load(directory: Path):
    manifest = json.loads((directory / "manifest.json").read_text())
    for key, entry in manifest["files"].items():
        data = (directory / entry["name"]).read_bytes()
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise SystemExit(f"{directory / entry['name']}: does not match the manifest ({key})")
    exported = jax.export.deserialize(bytearray((directory / "policy.jaxexport").read_bytes()))
    flat = load_file(str(directory / "params.safetensors"))
    params: dict = {}
    for keys in manifest["param_paths"]:
        node = params
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = flat["/".join(keys)]
    sp = spm.SentencePieceProcessor(model_proto=(directory / "tokenizer.model").read_bytes())
    return manifest, exported, params, sp


def prompt_ids(manifest: dict, sp, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
    tok, length = manifest["tokenizer"], manifest["max_prompt_tokens"]
    ids = np.full((len(instructions), length), tok["pad_id"], np.int32)
    for i, text in enumerate(instructions):
        text = manifest["prompt_template"].format(instruction=text.rstrip(". "))
        row = sp.encode(text) + [tok["eos_id"]]
        if len(row) > length:
            raise SystemExit(f"instruction {text!r}: {len(row)} tokens > {length}")
        ids[i, : len(row)] = row
    return ids, ids != tok["pad_id"]


def random_obs(manifest: dict, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = {}
    for spec in manifest["inputs"]:
        name, shape = spec["name"], [batch, *spec["shape"][1:]]
        if name.startswith("rgb/"):
            obs[name] = rng.integers(0, 256, shape).astype(np.uint8)
        elif name.startswith("depth/"):
            obs[name] = rng.uniform(0.3, 2.0, shape).astype(np.float32)
        elif name.startswith("K/"):
            h, w = manifest_image_size(manifest)
            k = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32)
            obs[name] = np.broadcast_to(k, shape).copy()
        elif name.startswith("cam2world/"):
            obs[name] = np.broadcast_to(np.eye(4, dtype=np.float32), shape).copy()
    return obs


def manifest_image_size(manifest: dict) -> tuple[int, int]:
    spec = next(s for s in manifest["inputs"] if s["name"].startswith("depth/"))
    return spec["shape"][1], spec["shape"][2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("artifact", type=Path)
    parser.add_argument("--instruction", action="append", default=None)
    parser.add_argument("--obs", type=Path, default=None)
    args = parser.parse_args()
    manifest, exported, params, sp = load(args.artifact)
    instructions = args.instruction or ["open the drawer"]
    if args.obs is not None:
        obs = dict(np.load(args.obs))
    else:
        obs = random_obs(manifest, len(instructions))
    names = [s["name"] for s in manifest["inputs"] if "/" in s["name"]]
    missing = [n for n in names if n not in obs]
    if missing:
        raise SystemExit(f"observations lack {missing}")
    ids, mask = prompt_ids(manifest, sp, instructions)
    actions, valid = exported.call(params, {n: obs[n] for n in names}, ids, mask)
    for text, a, v in zip(instructions, np.asarray(actions), np.asarray(valid), strict=True):
        print(f"{text!r}: {int(v.sum())} actions")
        for row in a[v]:
            print("  xyz", np.round(row[:3], 3), "rpy", np.round(row[3:6], 3), "grip", row[6])


if __name__ == "__main__":
    main()
