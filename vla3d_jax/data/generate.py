"""Synthetic dataset generation: expert episodes from MJX, annotated in 3D and in language, written
as ArrayRecord shards, resumable, deterministic for a seed.

Episodes are numbered 0..N-1; episode i is a function of (seed, i) alone, and batch b holds
episodes [b*E, (b+1)*E) (E = `episodes_per_shard`) and writes the shards `train-<b>` and
`val-<b>` (the split of an episode is a hash of its index). Finished batches are listed in the
manifest, so a rerun with `resume` continues after the last finished batch and produces the same
bytes as an uninterrupted run.
"""

import dataclasses
import functools
import json
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vla3d_jax.data import shards
from vla3d_jax.data.annotate import AnnotateConfig, annotate
from vla3d_jax.data.schema import ACTION_SIZE, SCHEMA_VERSION, Episode
from vla3d_jax.data.sim import (
    SIM_ACTION_BOUNDS,
    SIM_WORKSPACE,
    RecordConfig,
    Recorder,
    recorder_for,
)
from vla3d_jax.data.templates import FAMILIES, Annotator, TemplateConfig
from vla3d_jax.runtime import prepare_run_dir, write_json
from vla3d_jax.tokenizer import Tokenizer, TokenizerConfig
from vla3d_jax.tokens import ActionBounds, BoxBounds

GENERATOR_VERSION = "vla3d-jax-sim-1"
SPLITS = ("train", "val")


@dataclasses.dataclass(frozen=True)
class GenerateConfig:
    """Synthetic 3D-language-action data from the MJX experts."""

    out: str = "data/calvin"  # output directory
    episodes: int = 2048  # episode indices 0..episodes-1 are attempted (failures are dropped)
    # Worlds simulated in one batch = episodes per shard. Two batches are in host memory at
    # once: the next is simulated while this one is annotated and written.
    episodes_per_shard: int = 64
    seed: int = 0  # everything is a function of it
    val_fraction: float = 0.1  # share of episodes held out (by a hash of the episode index)
    record: RecordConfig = RecordConfig()
    # Clouds and boxes (annotate.bounds) and the <loc> bins (templates.box_bounds) share one
    # workspace, the sim scenes' own.
    annotate: AnnotateConfig = AnnotateConfig(bounds=SIM_WORKSPACE)
    templates: TemplateConfig = TemplateConfig(
        action_bounds=SIM_ACTION_BOUNDS, box_bounds=SIM_WORKSPACE
    )
    tokenizer: TokenizerConfig = TokenizerConfig(hard_vocab_limit=False)
    # A generated dataset whose tokenizer this one reuses instead of training its own, so that
    # the two can be trained on together (one model reads one vocabulary); its pieces must
    # encode every text of this dataset without an unknown piece. Empty: train one here.
    tokenizer_from: str = ""
    resume: bool = False  # continue an interrupted run in `out`
    overwrite: bool = False  # delete `out` first
    # Threads that annotate and encode a batch's episodes (any number gives the same bytes).
    host_threads: int = min(8, os.cpu_count() or 1)

    def __post_init__(self):
        if self.episodes < 1 or self.episodes_per_shard < 1:
            raise ValueError(
                f"GenerateConfig.episodes and episodes_per_shard must be >= 1, got "
                f"{self.episodes} and {self.episodes_per_shard}"
            )
        if self.host_threads < 1:
            raise ValueError(f"GenerateConfig.host_threads must be >= 1, got {self.host_threads}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(
                f"GenerateConfig.val_fraction must be in [0, 1), got {self.val_fraction}"
            )
        if self.annotate.bounds != self.templates.box_bounds:
            raise ValueError(
                "GenerateConfig.annotate.bounds and templates.box_bounds must be the same "
                f"workspace, got {self.annotate.bounds} and {self.templates.box_bounds}"
            )


def split_of(index: int, val_fraction: float) -> str:
    """ "val" for a fixed pseudo-random share of episode indices, else "train"."""
    h = (index * 2654435761 + 0x9E3779B9) % (1 << 32)
    return "val" if h / (1 << 32) < val_fraction else "train"


def _content_config(cfg: GenerateConfig) -> dict[str, Any]:
    """The fields that decide the data (not where it goes or how the run was started)."""
    d = dataclasses.asdict(cfg)
    for k in ("out", "resume", "overwrite", "episodes", "host_threads"):
        d.pop(k)
    return json.loads(json.dumps(d))


class _Moments:
    """Per-dimension count / sum / sum of squares / min / max, mergeable across shards."""

    @staticmethod
    def of(x: np.ndarray) -> dict[str, Any]:
        x = x.astype(np.float64)
        return {
            "count": int(x.shape[0]),
            "sum": x.sum(0).tolist(),
            "sumsq": (x * x).sum(0).tolist(),
            "min": x.min(0).tolist(),
            "max": x.max(0).tolist(),
        }

    @staticmethod
    def merge(parts: list[dict[str, Any]]) -> dict[str, Any] | None:
        parts = [p for p in parts if p and p["count"]]
        if not parts:
            return None
        count = sum(p["count"] for p in parts)
        total = np.sum([p["sum"] for p in parts], 0)
        sq = np.sum([p["sumsq"] for p in parts], 0)
        mean = total / count
        std = np.sqrt(np.maximum(sq / count - mean * mean, 0.0))
        return {
            "count": count,
            "mean": mean.tolist(),
            "std": std.tolist(),
            "min": np.min([p["min"] for p in parts], 0).tolist(),
            "max": np.max([p["max"] for p in parts], 0).tolist(),
        }


def _span(cfg: GenerateConfig, b: int) -> list[int]:
    e = cfg.episodes_per_shard
    return [b * e, min((b + 1) * e, cfg.episodes)]


def clipped_counts(
    actions: np.ndarray,
    boxes: np.ndarray,
    present: np.ndarray,
    action_bounds: ActionBounds,
    workspace: BoxBounds,
    tol: float = 1e-3,
) -> dict[str, int]:
    """What the bounds cut in one episode, counted instead of passed over: `action_steps`, the
    steps whose end-effector target (`actions[:, :3]`) lies outside the action bounds (their
    tokens clip to the edge bins); `boxes_at_bounds`, the present object boxes (`boxes[present]`)
    that reach a face of the workspace other than its floor, the table plane (the object goes on
    past it, and its box holds only the inside part)."""
    pos = np.asarray(actions)[:, :3]
    lo, hi = np.asarray(action_bounds.xyz_lo), np.asarray(action_bounds.xyz_hi)
    steps = np.any((pos < lo) | (pos > hi), axis=1)
    seen = np.asarray(boxes)[np.asarray(present)]  # [n, 6]
    w_lo, w_hi = np.asarray(workspace.lo), np.asarray(workspace.hi)
    at = np.any(seen[:, :2] <= w_lo[:2] + tol, axis=1) | np.any(seen[:, 3:] >= w_hi - tol, axis=1)
    return {"action_steps": int(steps.sum()), "boxes_at_bounds": int(at.sum())}


def _episode_records(
    cfg: GenerateConfig, annotator: Annotator, ep: Episode
) -> tuple[str, list[bytes], list[str], dict[str, int]]:
    """Annotate one episode and encode its samples -> (split, records, their families, what
    the bounds cut: `clipped_counts`)."""
    index = int(ep.metadata["index"])
    ann = annotate(ep, cfg.annotate, seed=(cfg.seed * 1_000_003 + index) % (1 << 31))
    split = split_of(index, cfg.val_fraction)
    samples = annotator.samples(ep, ann, cfg.seed)
    records = [shards.encode_sample(ep, ann, s, split) for s in samples]
    clipped = clipped_counts(
        ep.actions, ann.boxes, ann.box_present, cfg.templates.action_bounds, cfg.annotate.bounds
    )
    return split, records, [s.family for s in samples], clipped


def _simulate(cfg: GenerateConfig, recorder: Recorder, b: int) -> tuple[list[Episode], dict, float]:
    """Roll out batch `b` -> (its kept episodes, counts, seconds it took)."""
    t0 = time.perf_counter()
    episodes, counts = recorder.record(cfg.seed, np.arange(*_span(cfg, b)), cfg.episodes_per_shard)
    return episodes, counts, time.perf_counter() - t0


def _batch(
    cfg: GenerateConfig,
    annotator: Annotator,
    out: Path,
    b: int,
    episodes: list[Episode],
    counts: dict[str, int],
) -> dict[str, Any]:
    """Annotate and write batch `b` from its simulated episodes; return its manifest entry."""
    indices = np.arange(*_span(cfg, b))
    records: dict[str, list[bytes]] = {s: [] for s in SPLITS}
    record_families: dict[str, list[str]] = {s: [] for s in SPLITS}
    tasks: dict[str, int] = {}
    families: dict[str, int] = {}
    kept: dict[str, list[Episode]] = {s: [] for s in SPLITS}
    clipped = {"action_steps": 0, "boxes_at_bounds": 0}
    # Episodes are annotated and encoded by a thread pool (the PNG encoder and the jitted
    # annotation release the GIL) and collected in index order, so the bytes do not depend on
    # the number of threads.
    work = functools.partial(_episode_records, cfg, annotator)
    with ThreadPoolExecutor(cfg.host_threads) as pool:
        for ep, (split, recs, fams, clip) in zip(episodes, pool.map(work, episodes), strict=True):
            records[split].extend(recs)
            clipped = {k: clipped[k] + clip[k] for k in clipped}
            record_families[split].extend(fams)
            for family in fams:
                families[family] = families.get(family, 0) + 1
            tasks[ep.task] = tasks.get(ep.task, 0) + 1
            kept[split].append(ep)
    files = {}
    for split in SPLITS:
        if records[split]:
            files[split] = shards.write_shard(
                out / f"{split}-{b:05d}.array_record", records[split], record_families[split]
            )
    train = kept["train"]
    return {
        "batch": b,
        "indices": [int(indices[0]), int(indices[-1]) + 1],
        "files": files,
        "counts": counts,
        "episodes_per_split": {s: len(kept[s]) for s in SPLITS},
        "tasks": tasks,
        "families": families,
        "clipped": clipped,
        # Normalisation statistics come from the training split only.
        "actions": _Moments.of(np.concatenate([ep.actions for ep in train])) if train else None,
        "proprio": _Moments.of(np.concatenate([ep.proprio for ep in train])) if train else None,
    }


def _corpus(out: Path, files: list[str]):
    for name in files:
        for rec in shards.read_records(out / name):
            meta = shards.decode_meta(rec, name)
            yield meta["prompt"]
            yield meta["answer"]


def _tokenizer(cfg: GenerateConfig, out: Path, files: dict[str, list[str]]) -> Tokenizer:
    """Train the tokenizer on the training text, or reuse `cfg.tokenizer_from`'s after checking
    that it covers the text of every split; either way it is saved in `out/tokenizer`."""
    if not cfg.tokenizer_from:
        return cfg.tokenizer.train(_corpus(out, files["train"]), out / "tokenizer")
    source = Path(cfg.tokenizer_from) / "tokenizer"
    if not source.is_dir():
        raise FileNotFoundError(
            f"GenerateConfig.tokenizer_from={cfg.tokenizer_from!r}: no tokenizer/ directory there"
        )
    tokenizer = Tokenizer.load(source)
    for split in SPLITS:
        for text in _corpus(out, files.get(split, [])):
            if tokenizer.unk_id in tokenizer.encode(text, add_eos=False):
                raise ValueError(
                    f"GenerateConfig.tokenizer_from={cfg.tokenizer_from!r}: its tokenizer has no "
                    f"pieces for part of the {split} text {text!r} of {out}; generate the dataset "
                    "with the larger vocabulary first and reuse its tokenizer here"
                )
    tokenizer.save(out / "tokenizer")
    return tokenizer


def _finish(cfg: GenerateConfig, recorder: Recorder, out: Path, manifest: dict) -> dict[str, Any]:
    """Write dataset_info.json (and the tokenizer, see `_tokenizer`)."""
    entries = sorted(manifest["shards"], key=lambda x: x["batch"])
    files = {s: [e["files"][s]["file"] for e in entries if s in e["files"]] for s in SPLITS}
    # Each shard's record families, in the order of `files`; absent when any shard was written
    # before shards carried them (a resumed old run): loaders then read every record's meta.
    family_index = {
        s: [e["files"][s].get("family_index") for e in entries if s in e["files"]] for s in SPLITS
    }
    if any(part is None for parts in family_index.values() for part in parts):
        family_index = None

    def total(key: str) -> dict[str, int]:
        out_: dict[str, int] = {}
        for e in entries:
            for k, v in e[key].items():
                out_[k] = out_.get(k, 0) + v
        return out_

    if not files["train"]:
        raise RuntimeError(f"{out}: no training episodes were kept; see the counts in the manifest")
    tokenizer = _tokenizer(cfg, out, files)
    h, w = cfg.record.image_size
    info = {
        "generator": GENERATOR_VERSION,
        "schema_version": SCHEMA_VERSION,
        "record_version": shards.RECORD_VERSION,
        "seed": cfg.seed,
        "config": _content_config(cfg) | {"episodes": cfg.episodes},
        "source": f"sim/{'playtable' if cfg.record.suite == 'calvin' else 'rlbench'}",
        "shards": files,
        **({"family_index": family_index} if family_index else {}),
        "num_records": {
            s: sum(e["files"][s]["records"] for e in entries if s in e["files"]) for s in SPLITS
        },
        "episodes": total("counts") | {"per_split": total("episodes_per_split")},
        "tasks": total("tasks"),
        "families": total("families"),
        # What the bounds cut (`clipped_counts`); absent when a shard was written before shards
        # counted it.
        **({"clipped": total("clipped")} if all("clipped" in e for e in entries) else {}),
        "statistics": {
            "actions": _Moments.merge([e["actions"] for e in entries]),
            "proprio": _Moments.merge([e["proprio"] for e in entries]),
        },
        "features": {
            "views": list(cfg.record.views),
            "image_size": [h, w],
            "rgb": "PNG uint8 [H, W, 3] per view",
            "depth": "PNG uint16 millimetres [H, W] per view, 0 = no return",
            "K": "float32 [V, 3, 3]",
            "cam2world": "float32 [V, 4, 4] (OpenCV camera axes, world frame)",
            "cloud": f"xyz float16 [{cfg.annotate.num_points}, 3], rgb uint8, valid bool",
            "action_size": ACTION_SIZE,
            "max_scenes": 2,
            "families": list(cfg.templates.families),
        },
        "tasks_available": list(recorder.task_names),
        "tokenizer": tokenizer.metadata,
    }
    write_json(out / shards.INFO, info)
    return info


def generate(cfg: GenerateConfig, progress: bool = True) -> dict[str, Any]:
    """Generate (or resume) the dataset in `cfg.out`; return its dataset_info."""
    out = Path(cfg.out)
    manifest = shards.load_manifest(out) if cfg.resume else None
    if cfg.resume and manifest is None and out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: --resume, but it holds no {shards.MANIFEST}")
    if manifest is not None:
        if manifest["config"] != _content_config(cfg):
            raise ValueError(
                f"{out}: --resume with a different configuration than the one that started the "
                "run; use the same config (only --episodes may grow) or --overwrite"
            )
    else:
        prepare_run_dir(out, overwrite=cfg.overwrite, resume=cfg.resume)
        if cfg.overwrite:  # our own files only: shards, manifest, info, tokenizer
            for old in [*out.glob("*.array_record"), out / shards.MANIFEST, out / shards.INFO]:
                old.unlink(missing_ok=True)
            shutil.rmtree(out / "tokenizer", ignore_errors=True)
        manifest = {"generator": GENERATOR_VERSION, "config": _content_config(cfg), "shards": []}
        shards.save_manifest(out, manifest)
    for stale in out.glob("*.tmp"):  # a shard interrupted mid-write: redone below
        stale.unlink()
    recorder = recorder_for(cfg.record)
    annotator = Annotator(cfg.templates)
    num_batches = -(-cfg.episodes // cfg.episodes_per_shard)
    # A batch that was cut short by a smaller --episodes is redone in full (same bytes for the
    # episodes it had); batches beyond the new count are dropped from the dataset.
    manifest["shards"] = [e for e in manifest["shards"] if e["indices"] == _span(cfg, e["batch"])]
    done = {e["batch"] for e in manifest["shards"]}
    todo = [b for b in range(num_batches) if b not in done]
    finished = sum(e["indices"][1] - e["indices"][0] for e in manifest["shards"])
    bar = tqdm(
        total=cfg.episodes, initial=finished, unit="ep", disable=not progress, desc="generate"
    )
    t0, attempted = time.perf_counter(), 0
    # The next batch is simulated (on the device) while the host annotates and writes this one.
    # An interrupt waits for the simulation in flight; every shard written is in the manifest.
    with ThreadPoolExecutor(1) as sim:
        pending = sim.submit(_simulate, cfg, recorder, todo[0]) if todo else None
        for i, b in enumerate(todo):
            episodes, counts, sim_s = pending.result()
            if i + 1 < len(todo):
                pending = sim.submit(_simulate, cfg, recorder, todo[i + 1])
            t_host = time.perf_counter()
            entry = _batch(cfg, annotator, out, b, episodes, counts)
            manifest["shards"].append(entry)
            shards.save_manifest(out, manifest)
            n = entry["indices"][1] - entry["indices"][0]
            attempted += n
            bar.update(n)
            bar.set_postfix(
                ep_s=f"{attempted / (time.perf_counter() - t0):.2f}",
                sim_s=f"{sim_s:.1f}",
                host_s=f"{time.perf_counter() - t_host:.1f}",
                refresh=False,
            )
    bar.close()
    return _finish(cfg, recorder, out, manifest)


__all__ = ["FAMILIES", "GenerateConfig", "generate", "split_of"]
