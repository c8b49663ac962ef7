"""The Grain input pipeline: shards of one or more datasets -> global shuffle -> per-process shard
-> decode + tokenise -> fixed-shape batches -> globally sharded `jax.Array`s.

    loader = Loader(["data/calvin"], "train", LoaderConfig(batch_size=32), tokenizer, mesh)
    batch = next(loader)          # dict of jax.Arrays sharded over the mesh's batch axes
    state = loader.get_state()    # JSON-able; loader.set_state(state) resumes exactly

Several datasets are mixed with weights proportional to the square root of their sizes (as the
public 3D-VLA code does), or with explicit weights. Every field has a fixed shape; what a sample
lacks is padded and flagged by a mask (`scene_valid`, `has_goal`, `has_box`), never silently
filled in as if it were data.
"""

import dataclasses
import json
import math
import signal
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import grain
import jax
import numpy as np
from jax.sharding import Mesh

from vla3d_jax import sharding
from vla3d_jax.data import shards
from vla3d_jax.data.templates import FAMILIES, GOAL_BOXES, GOAL_FAMILIES, goal_box_variant
from vla3d_jax.tokenizer import Tokenizer

# Constrained-decoding modes per family (models/decoding.py: FREE 0, BOX 1, ACTIONS 2).
MODE_FREE, MODE_BOX, MODE_ACTIONS = 0, 1, 2
FAMILY_MODES = {
    "localization": MODE_BOX,
    "key_actions": MODE_ACTIONS,
    "dense_actions": MODE_ACTIONS,
    "goal_key_actions": MODE_ACTIONS,
}


@dataclasses.dataclass(frozen=True)
class LoaderConfig:
    """Batching, tokenisation and mixing of the input pipeline."""

    batch_size: int = 32  # global batch (split over JAX processes)
    max_prompt_tokens: int = 128  # prompt ids per sample (longer prompts are an error)
    max_answer_tokens: int = 96  # answer ids per sample, eos included
    max_scenes: int = 2  # <scene> slots per sample
    families: tuple[str, ...] = ()  # keep only these task families; () = all
    # (family, n): each training record of the family is read n times per epoch (the training
    # split only: held-out loaders are never re-weighted); needs the dataset's family index.
    family_repeats: tuple[tuple[str, int], ...] = ()
    weights: tuple[float, ...] = ()  # per dataset mixing weights; () = sqrt(size)
    seed: int = 0  # shuffle seed
    num_epochs: int | None = None  # None: repeat forever
    read_threads: int = 4  # Grain read threads (threads, not processes; per worker if any)
    # Grain worker processes that decode and batch (0: this process's read threads alone).
    # Decoding holds the GIL for part of each record, so threads alone level off at a few
    # hundred samples/s; workers scale with the host's cores. Each worker reads an interleaved
    # slice of the shuffled order: the batches depend on `workers`, and a run resumes only
    # with the number it started with. Held-out loaders always use 0 (the same batches).
    workers: int = 0
    goal_fields: bool = True  # decode goal images and clouds (off for LLM-only training)
    # Object boxes of goal samples: "stored" (in the answer's goal span), "prompt" (also in the
    # prompt) or "none" (removed); see `templates.goal_box_variant`.
    goal_boxes: str = "stored"

    def __post_init__(self):
        if self.batch_size < 1:
            raise ValueError(f"LoaderConfig.batch_size must be >= 1, got {self.batch_size}")
        if self.workers < 0:
            raise ValueError(f"LoaderConfig.workers must be >= 0, got {self.workers}")
        unknown = set(self.families) - set(FAMILIES)
        if unknown:
            raise ValueError(f"LoaderConfig.families: unknown {sorted(unknown)}")
        for family, n in self.family_repeats:
            if family not in FAMILIES or not isinstance(n, int) or n < 1:
                raise ValueError(
                    f"LoaderConfig.family_repeats: ({family!r}, {n!r}) must name a family of "
                    f"{FAMILIES} and an int >= 1"
                )
        if self.goal_boxes not in GOAL_BOXES:
            raise ValueError(
                f"LoaderConfig.goal_boxes must be one of {GOAL_BOXES}, got {self.goal_boxes!r}"
            )


def dataset_info(directory: str | Path) -> dict[str, Any]:
    path = Path(directory) / shards.INFO
    if not path.exists():
        raise shards.ShardError(f"{directory}: no {shards.INFO}; is this a generated dataset?")
    return json.loads(path.read_text())


class _Decode(grain.transforms.Map):
    """Record bytes -> a dict of fixed-shape numpy arrays (see `Loader`)."""

    def __init__(self, cfg: LoaderConfig, tokenizer: Tokenizer, info: dict[str, Any]):
        self.cfg, self.tok = cfg, tokenizer
        feat = info["features"]
        self.views, (self.h, self.w) = len(feat["views"]), feat["image_size"]
        self.points = info["config"]["annotate"]["num_points"]

    def map(self, record: bytes) -> dict[str, np.ndarray]:
        cfg, v, h, w = self.cfg, self.views, self.h, self.w
        d = shards.decode_sample(record)
        meta = d["meta"]
        where = f"record of episode {meta['episode_id']!r} ({meta['family']})"
        s = cfg.max_scenes
        if len(d["scenes"]) > s:
            raise ValueError(f"{where}: {len(d['scenes'])} scenes > max_scenes={s}")
        out = {
            "rgb": np.zeros((s, v, h, w, 3), np.uint8),
            "depth": np.full((s, v, h, w), np.inf, np.float32),
            "K": np.tile(np.eye(3, dtype=np.float32), (s, v, 1, 1)),
            "cam2world": np.tile(np.eye(4, dtype=np.float32), (s, v, 1, 1)),
            "scene_valid": np.zeros(s, bool),
        }
        for i, frame in enumerate(d["scenes"]):
            if frame["rgb"].shape != (v, h, w, 3):
                raise ValueError(
                    f"{where}: scene images {frame['rgb'].shape}, expected {(v, h, w, 3)}"
                )
            for k in ("rgb", "depth", "K", "cam2world"):
                out[k][i] = frame[k]
            out["scene_valid"][i] = True
        prompt, answer = meta["prompt"], meta["answer"]
        try:
            if meta["family"] in GOAL_FAMILIES:
                prompt, answer = goal_box_variant(
                    prompt, answer, meta["instruction"], cfg.goal_boxes
                )
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        ids = {}
        for name, text, limit in (("prompt", prompt, "max_prompt_tokens"),
                                  ("answer", answer, "max_answer_tokens")):  # fmt: skip
            try:
                ids[name] = self.tok.encode_batch([text], getattr(cfg, limit))
            except ValueError as err:
                raise ValueError(
                    f"{where}: its {name} is longer than LoaderConfig.{limit}="
                    f"{getattr(cfg, limit)} ({err}); raise --loader.{limit.replace('_', '-')}"
                ) from None
        (p_ids, p_mask), (a_ids, a_mask) = ids["prompt"], ids["answer"]
        out |= {
            "prompt_ids": p_ids[0],
            "prompt_mask": p_mask[0],
            "answer_ids": a_ids[0],
            "answer_mask": a_mask[0],
            "family": np.int32(FAMILIES.index(meta["family"])),
            "mode": np.int32(FAMILY_MODES.get(meta["family"], MODE_FREE)),
            "has_box": np.bool_(meta["target_box"] is not None),
            "target_box": np.asarray(meta["target_box"] or np.zeros(6), np.float32),
        }
        if cfg.goal_fields:
            out |= self._goal(d["goal"])
        return out

    def _goal(self, goal: dict | None) -> dict[str, np.ndarray]:
        v, h, w, n = self.views, self.h, self.w, self.points
        out = {
            "has_goal": np.bool_(goal is not None),
            "goal_rgb": np.zeros((v, h, w, 3), np.uint8),
            "goal_depth": np.full((v, h, w), np.inf, np.float32),
        }
        for key in ("start", "goal"):
            out[f"{key}_xyz"] = np.zeros((n, 3), np.float32)
            out[f"{key}_colors"] = np.zeros((n, 3), np.uint8)
            out[f"{key}_points_valid"] = np.zeros(n, bool)
        if goal is not None:
            out["goal_rgb"], out["goal_depth"] = goal["frame"]["rgb"], goal["frame"]["depth"]
            for key in ("start", "goal"):
                c = goal[f"{key}_cloud"]
                out[f"{key}_xyz"] = c["xyz"].astype(np.float32)
                out[f"{key}_colors"] = c["rgb"]
                out[f"{key}_points_valid"] = c["valid"]
        return out


class _Rows:
    """The records `rows` of a random-access source, in that order."""

    def __init__(self, source, rows: np.ndarray):
        self.source, self.rows = source, rows

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int):
        return self.source[int(self.rows[i])]


def family_rows(
    directory: str | Path,
    info: dict[str, Any],
    split: str,
    families: Sequence[str],
    total: int,
    repeats: Mapping[str, int] | None = None,
) -> np.ndarray | None:
    """Indices (over the split's shards, in order, `total` records) of the records of
    `families`, from the dataset's `family_index`; None for a dataset written without one.
    A record of a family in `repeats` appears that many times in a row."""
    repeats = repeats or {}
    index = info.get("family_index")
    if index is None:
        return None
    where = f"{Path(directory) / shards.INFO} family_index[{split!r}]"
    files, parts = info["shards"].get(split, []), index.get(split)
    if parts is None or len(parts) != len(files):
        raise shards.ShardError(f"{where}: expected one entry per shard of {files}")
    rows, offset = [], 0
    for part in parts:
        local = np.asarray(part["rows"], np.int64)
        times = np.array([(n in families) * repeats.get(n, 1) for n in part["names"]], np.int64)
        rows.append(offset + np.repeat(np.arange(len(local)), times[local]))
        offset += len(local)
    if offset != total:
        raise shards.ShardError(f"{where}: covers {offset} records, but the shards hold {total}")
    rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    if not len(rows):
        raise ValueError(
            f"{directory}: the {split!r} split holds no records of families {list(families)}; "
            f"it has {sorted(info.get('families', {}))}"
        )
    return rows


class _FamilyFilter(grain.transforms.Filter):
    def __init__(self, families: tuple[str, ...]):
        self.families = families

    def filter(self, record: bytes) -> bool:
        # Only the meta is read: decoding every record a filter drops would cost more than
        # decoding the ones it keeps.
        return shards.decode_meta(record)["family"] in self.families


def make_dataset(
    directories: Sequence[str | Path], split: str, cfg: LoaderConfig, tokenizer: Tokenizer
) -> grain.IterDataset:
    """The per-process Grain dataset of numpy batches (see the module docstring)."""
    if not directories:
        raise ValueError("make_dataset: no dataset directories given")
    infos = [dataset_info(d) for d in directories]
    first = infos[0]["features"]
    for d, info in zip(directories, infos, strict=True):
        f = info["features"]
        if (f["views"], f["image_size"]) != (first["views"], first["image_size"]):
            raise ValueError(
                f"{d}: views {f['views']} at {f['image_size']} differ from {directories[0]}'s "
                f"{first['views']} at {first['image_size']}; datasets mixed in one batch must match"
            )
    parts, unindexed = [], False
    repeats = dict(cfg.family_repeats) if split == "train" else {}
    for d, info in zip(directories, infos, strict=True):
        source = grain.sources.ArrayRecordDataSource([str(p) for p in shards.shard_paths(d, split)])
        if cfg.families or repeats:
            rows = family_rows(d, info, split, cfg.families or FAMILIES, len(source), repeats)
            if rows is None and repeats:
                raise ValueError(
                    f"{d}: LoaderConfig.family_repeats needs the dataset's family_index, which "
                    "this dataset (written by an older version) lacks; regenerate it"
                )
            if rows is None:
                unindexed = True
            else:
                source = _Rows(source, rows)
        parts.append(grain.MapDataset.source(source))
    sizes = [len(p) for p in parts]
    if cfg.weights and len(cfg.weights) != len(parts):
        raise ValueError(
            f"LoaderConfig.weights: {len(cfg.weights)} weights for {len(parts)} datasets"
        )
    weights = list(cfg.weights) if cfg.weights else [math.sqrt(n) for n in sizes]
    ds = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights)
    ds = ds.shuffle(seed=cfg.seed).repeat(cfg.num_epochs)
    ds = ds[jax.process_index() :: jax.process_count()]
    if unindexed:  # a dataset without family_index: read each record's meta to pick
        ds = ds.filter(_FamilyFilter(cfg.families))
    ds = ds.map(_Decode(cfg, tokenizer, infos[0]))
    per_process = cfg.batch_size // jax.process_count()
    if per_process * jax.process_count() != cfg.batch_size:
        raise ValueError(
            f"LoaderConfig.batch_size {cfg.batch_size} must split evenly over "
            f"{jax.process_count()} processes"
        )
    opts = grain.ReadOptions(num_threads=cfg.read_threads, prefetch_buffer_size=2 * per_process)
    batches = ds.to_iter_dataset(opts).batch(per_process, drop_remainder=True)
    if cfg.workers:
        mp = grain.MultiprocessingOptions(num_workers=cfg.workers, per_worker_buffer_size=2)
        batches = batches.mp_prefetch(mp, worker_init_fn=_ignore_sigint)
    return batches


def _ignore_sigint(worker_index: int, worker_count: int) -> None:
    """Run in each loader worker process as it starts: a Ctrl-C (or a time limit's SIGINT),
    which reaches the whole process group, is left to the training process, which finishes
    the step in flight, checkpoints and then closes the loader, stopping the workers. A worker
    that took the signal itself would die, and the training process would fail on its next
    batch instead of saving."""
    del worker_index, worker_count
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class Loader:
    """Iterator of globally sharded batches with a checkpointable position. With
    `LoaderConfig.workers` it owns worker processes: `close()` it (or use it as a context
    manager) when done; they are also stopped when it is garbage-collected."""

    def __init__(
        self,
        directories: Sequence[str | Path],
        split: str,
        cfg: LoaderConfig,
        tokenizer: Tokenizer,
        mesh: Mesh | None = None,
    ):
        self.cfg, self.mesh = cfg, mesh
        self._it = iter(make_dataset(directories, split, cfg, tokenizer))

    def __iter__(self) -> "Loader":
        return self

    def __next__(self) -> dict[str, Any]:
        batch = next(self._it)
        if self.cfg.workers:  # shared-memory arrays from the workers -> plain arrays (freed)
            batch = {k: np.array(v) for k, v in batch.items()}
        return batch if self.mesh is None else sharding.shard_batch(batch, self.mesh)

    def get_state(self) -> dict[str, Any]:
        state = self._it.get_state()
        return {"workers": self.cfg.workers, "grain": state} if self.cfg.workers else state

    def set_state(self, state: dict[str, Any]) -> None:
        workers = state.get("workers", 0) if "grain" in state else 0
        if workers != self.cfg.workers:
            raise ValueError(
                f"loader state saved with LoaderConfig.workers={workers}, but this loader has "
                f"workers={self.cfg.workers}: each worker reads its own slice of the order, so a "
                f"run resumes only with the number of workers it started with ({workers})"
            )
        self._it.set_state(state["grain"] if workers else state)

    def close(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
