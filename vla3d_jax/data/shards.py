"""On-disk dataset: ArrayRecord shards with one record per sample, a manifest of finished shards
(so an interrupted generation resumes without losing or duplicating episodes), and
`dataset_info.json`.

A record is a msgpack map (flax.serialization) of:
  meta    JSON text: ids, family, prompt, answer, paraphrase, views, targets (box, actions)
  scenes  per <scene>, in order: rgb PNG bytes per view, depth uint16 millimetre PNG bytes per view
          (0 = no return, decoded back to inf), K [V, 3, 3] and cam2world [V, 4, 4] float32
  goal    (goal-generation samples) the goal frame in the same layout, plus the initial and goal
          clouds: xyz float16 [N, 3], rgb uint8 [N, 3], valid bool [N]

Depth beyond 65.535 m cannot be written in uint16 millimetres and is an error, not a clip.
Shards are written to `<name>.tmp` and renamed once complete; the manifest is rewritten
atomically after each shard, so a crash loses at most the shard being written.
"""

import hashlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import msgpack
import numpy as np
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter
from flax import serialization

from vla3d_jax.data.annotate import Annotation
from vla3d_jax.data.schema import Episode
from vla3d_jax.data.templates import Sample
from vla3d_jax.runtime import write_json

MANIFEST = "manifest.json"
INFO = "dataset_info.json"
RECORD_VERSION = 1
_MAX_DEPTH_MM = 65535


class ShardError(ValueError):
    """A shard, record or manifest that cannot be read as this format."""


# ---------------------------------------------------------------------------- encoding


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of uint8 [H, W, 3] RGB or uint16 [H, W] (lossless, deterministic)."""
    if image.dtype == np.uint8 and image.ndim == 3:
        image = image[..., ::-1]  # OpenCV writes BGR
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ShardError(f"PNG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def decode_png(data: bytes, what: str) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ShardError(f"{what}: not a PNG image")
    return image[..., ::-1].copy() if image.ndim == 3 else image


def depth_to_mm(depth: np.ndarray, where: str) -> np.ndarray:
    """Metric depth (inf = no return) -> uint16 millimetres (0 = no return)."""
    finite = np.isfinite(depth)
    mm = np.where(finite, np.round(depth * 1000.0), 0.0)
    if (mm > _MAX_DEPTH_MM).any():
        raise ShardError(f"{where}: depth {depth[finite].max():.2f} m exceeds 65.535 m")
    return mm.astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    return np.where(mm > 0, mm.astype(np.float32) / 1000.0, np.inf).astype(np.float32)


def _frame(ep: Episode, f: int) -> dict[str, Any]:
    where = f"episode {ep.episode_id!r} frame {f}"
    views = range(len(ep.views))
    return {
        "rgb": [encode_png(ep.rgb[f, v]) for v in views],
        "depth": [encode_png(depth_to_mm(ep.depth[f, v], where)) for v in views],
        "K": ep.intrinsics[f],
        "cam2world": ep.cam2world[f],
    }


def _cloud(ann: Annotation, f: int) -> dict[str, np.ndarray]:
    return {
        "xyz": ann.points[f].astype(np.float16),
        "rgb": ann.colors[f],
        "valid": ann.points_valid[f],
    }


def _array(x) -> Any:
    return None if x is None else np.asarray(x, np.float32).tolist()


def encode_sample(ep: Episode, ann: Annotation, s: Sample, split: str) -> bytes:
    """One record's bytes (see the module docstring)."""
    meta = {
        "version": RECORD_VERSION,
        "episode_id": ep.episode_id,
        "source": ep.source,
        "task": ep.task,
        "instruction": ep.instruction,
        "split": split,
        "family": s.family,
        "prompt": s.prompt,
        "answer": s.answer,
        "paraphrase": s.paraphrase,
        "views": list(ep.views),
        "scene_frames": list(s.scene_frames),
        "scene_steps": [int(ep.frame_steps[f]) for f in s.scene_frames],
        "goal_frame": s.goal_frame,
        "target_box": _array(s.target_box),
        "target_actions": _array(s.target_actions),
        "extra": dict(s.extra),
    }
    record: dict[str, Any] = {
        "meta": json.dumps(meta, sort_keys=True),
        "scenes": {str(i): _frame(ep, f) for i, f in enumerate(s.scene_frames)},
    }
    if s.goal_frame is not None:
        record["goal"] = {
            "frame": _frame(ep, s.goal_frame),
            "start_cloud": _cloud(ann, s.scene_frames[0]),
            "goal_cloud": _cloud(ann, s.goal_frame),
        }
    return serialization.msgpack_serialize(record)


def _decode_frame(raw: Mapping[str, Any], what: str) -> dict[str, np.ndarray]:
    rgb = np.stack([decode_png(b, f"{what} rgb") for b in raw["rgb"]])
    depth = np.stack([mm_to_depth(decode_png(b, f"{what} depth")) for b in raw["depth"]])
    return {
        "rgb": rgb,
        "depth": depth,
        "K": np.asarray(raw["K"], np.float32),
        "cam2world": np.asarray(raw["cam2world"], np.float32),
    }


def _check_version(meta: Mapping[str, Any], where: str) -> None:
    if meta.get("version") != RECORD_VERSION:
        raise ShardError(
            f"{where}: record version {meta.get('version')}, expected {RECORD_VERSION}"
        )


def decode_meta(data: bytes, where: str = "record") -> dict[str, Any]:
    """A record's meta alone (prompt, answer, family, ...), its images left encoded: for
    passes that need only the text, where decoding every PNG would cost most of the time."""
    try:
        meta = json.loads(msgpack.unpackb(data, raw=False)["meta"])
    except Exception as err:  # noqa: BLE001 - re-raised naming the record
        raise ShardError(f"{where}: not a vla3d-jax sample record ({err})") from err
    _check_version(meta, where)
    return meta


def decode_sample(data: bytes, where: str = "record") -> dict[str, Any]:
    """Record bytes -> {"meta": dict, "scenes": [frame dicts], "goal": dict | None}."""
    try:
        raw = serialization.msgpack_restore(data)
        meta = json.loads(raw["meta"])
    except Exception as err:  # noqa: BLE001 - re-raised naming the record
        raise ShardError(f"{where}: not a vla3d-jax sample record ({err})") from err
    _check_version(meta, where)
    scenes = [
        _decode_frame(raw["scenes"][str(i)], f"{where} scene {i}")
        for i in range(len(raw["scenes"]))
    ]
    goal = None
    if "goal" in raw:
        g = raw["goal"]
        goal = {
            "frame": _decode_frame(g["frame"], f"{where} goal"),
            "start_cloud": {k: np.asarray(v) for k, v in g["start_cloud"].items()},
            "goal_cloud": {k: np.asarray(v) for k, v in g["goal_cloud"].items()},
        }
    return {"meta": meta, "scenes": scenes, "goal": goal}


# ------------------------------------------------------------------------ shards on disk


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_shard(path: Path, records: list[bytes], families: list[str]) -> dict[str, Any]:
    """Write records to `path` through a temporary name; return its manifest entry, which
    holds the family of every record (`family_index`) so that a loader can pick families
    without reading the records it does not want."""
    if len(families) != len(records):
        raise ValueError(f"{path}: {len(records)} records but {len(families)} families")
    tmp = path.with_name(path.name + ".tmp")
    writer = ArrayRecordWriter(str(tmp), "group_size:1")
    try:
        for r in records:
            writer.write(r)
    finally:
        writer.close()
    os.replace(tmp, path)
    names = sorted(set(families))
    number = {name: i for i, name in enumerate(names)}
    index = {"names": names, "rows": [number[f] for f in families]}
    return {
        "file": path.name,
        "records": len(records),
        "sha256": sha256(path),
        "family_index": index,
    }


def read_records(path: str | os.PathLike) -> Iterator[bytes]:
    """Every record of one shard, in order."""
    reader = ArrayRecordReader(str(path))
    try:
        n = reader.num_records()
        for i in range(n):
            yield reader.read([i])[0]
    finally:
        reader.close()


def load_manifest(out: Path) -> dict[str, Any] | None:
    path = out / MANIFEST
    if not path.exists():
        return None
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ShardError(f"{path}: not valid JSON ({err})") from err
    for key in ("config", "shards"):
        if key not in manifest:
            raise ShardError(f"{path}: missing field {key!r}")
    return manifest


def save_manifest(out: Path, manifest: Mapping[str, Any]) -> None:
    write_json(out / MANIFEST, manifest)


def shard_paths(directory: str | os.PathLike, split: str) -> list[Path]:
    """The finished shard files of `split`, from the dataset's info (or manifest), checked to
    exist; a dataset that is still being generated is an error."""
    directory = Path(directory)
    info_path = directory / INFO
    if not info_path.exists():
        raise ShardError(
            f"{directory}: no {INFO}; generate the dataset first (or let an interrupted run "
            "finish with --resume)"
        )
    info = json.loads(info_path.read_text())
    files = info.get("shards", {}).get(split)
    if files is None:
        raise ShardError(f"{info_path}: no split {split!r}; has {sorted(info.get('shards', {}))}")
    paths = [directory / f for f in files]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise ShardError(f"{info_path}: shard files missing: {missing[:3]}")
    return paths
