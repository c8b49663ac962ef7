"""LeRobot datasets (codebase v2.0, v2.1 and v3.0) read with pyarrow and PyAV, without the
`lerobot` package.

Layouts (paths are templates from `meta/info.json`):
- v2.x: `meta/episodes.jsonl` ({episode_index, tasks, length} per line), `meta/tasks.jsonl`
  ({task_index, task}), one parquet per episode `data/chunk-{episode_chunk:03d}/
  episode_{episode_index:06d}.parquet`, one video per episode and camera `videos/chunk-
  {episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4` (chunk = index // chunks_size).
- v3.0: `meta/episodes/chunk-*/file-*.parquet` (one row per episode: tasks, length,
  data/chunk_index, data/file_index, videos/{key}/chunk_index, .../file_index,
  .../from_timestamp), `meta/tasks.parquet` (task_index and the task text), many episodes per
  `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet` and per `videos/{video_key}/
  chunk-{chunk_index:03d}/file-{file_index:03d}.mp4` (an episode starts at from_timestamp).

Each parquet row is a control step: `observation.state` -> proprio, `action` -> actions through
`ActionMapping` (LeRobot robots mostly record joint targets, so there is no default). Camera keys
(`dtype` video, or image stored in the parquet) become views with fixed cameras from the config.
LeRobot has no depth: it comes from `DepthFromVideo` (an estimator plus scale alignment), or the
reader raises. A row whose video frame is missing (no decoded frame within `frame_tolerance_s`
of its timestamp) is an error: a LeRobot episode is dense by construction, so a gap means a
broken file, not an asynchronous sensor.
"""

import dataclasses
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vla3d_jax.data.depth_align import DepthFromVideo, estimate_video_depth
from vla3d_jax.data.readers.common import (
    ActionMapping,
    CameraSpec,
    ReaderError,
    decode_image,
    fixed_cameras,
    frame_indices,
    make_episode,
)
from vla3d_jax.data.schema import Episode

VERSIONS = ("v2.0", "v2.1", "v3.0")
_ROW = "episode row"  # rows are counted within the episode, in frame_index order


@dataclasses.dataclass(frozen=True)
class LeRobotView:
    """One camera feature of the dataset."""

    name: str  # view name in the episode ("top", "wrist")
    key: str  # feature key, e.g. "observation.images.top" (dtype "video" or "image")
    camera: CameraSpec  # fixed intrinsics and cam2world (LeRobot stores no calibration)


@dataclasses.dataclass(frozen=True)
class LeRobotConfig:
    """How a LeRobot dataset maps to episodes."""

    views: tuple[LeRobotView, ...]
    depth_from_video: DepthFromVideo | None = None  # required: LeRobot datasets carry no depth
    actions: ActionMapping = ActionMapping()  # raw `action` rows -> 7-DoF absolute targets
    state_key: str | None = "observation.state"  # -> proprio; None: no proprio
    action_key: str = "action"
    frame_stride: int = 1  # keep every k-th row's images (and always the last)
    frame_tolerance_s: float | None = None  # video frame to row timestamp; None: half a frame
    source: str | None = None  # Episode.source; None: the dataset directory's name
    success: bool = True  # demonstrations are successes unless told otherwise

    def __post_init__(self):
        if not self.views:
            raise ValueError("views: expected at least one LeRobotView")
        if self.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {self.frame_stride}")


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ReaderError(path, "missing (is this a LeRobot dataset root?)") from None
    except json.JSONDecodeError as err:
        raise ReaderError(path, f"invalid JSON: {err}") from err


def _jsonl(path: Path) -> list[dict]:
    if not path.exists():
        raise ReaderError(path, "missing")
    rows = []
    for line_no, line in enumerate(path.read_text().splitlines(), start=1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as err:
                raise ReaderError(
                    path, f"invalid JSON: {err}", record=line_no, record_kind="line"
                ) from err
    return rows


def _parquet(path: Path) -> pa.Table:
    try:
        return pq.read_table(path)
    except FileNotFoundError:
        raise ReaderError(path, "missing parquet file") from None
    except (pa.ArrowException, OSError) as err:
        raise ReaderError(path, f"unreadable parquet: {err}") from err


def _rows(table: pa.Table) -> list[dict]:
    keep = [c for c in table.column_names if not c.startswith("stats/")]
    return table.select(keep).to_pylist()


@dataclasses.dataclass(frozen=True)
class LeRobotMeta:
    """What `meta/` says: version, fps, features, the episodes table and the tasks."""

    root: Path
    info: dict
    episodes: dict[int, dict]  # episode_index -> its row of the episodes table
    tasks: dict[int, str]  # task_index -> task text

    @property
    def version(self) -> str:
        return str(self.info["codebase_version"])

    @property
    def fps(self) -> float:
        return float(self.info["fps"])


def load_meta(root: str | Path) -> LeRobotMeta:
    """Read `meta/` of a LeRobot v2.0 / v2.1 / v3.0 dataset; raise ReaderError on anything
    missing or of another version."""
    root = Path(root)
    info_path = root / "meta" / "info.json"
    info = _json(info_path)
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise ReaderError(info_path, f"codebase_version {version!r}: expected one of {VERSIONS}")
    for key in ("fps", "features", "data_path"):
        if key not in info:
            raise ReaderError(info_path, f"missing key {key!r}")
    if version.startswith("v2"):
        episodes = _jsonl(root / "meta" / "episodes.jsonl")
        task_rows = _jsonl(root / "meta" / "tasks.jsonl")
    else:
        files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise ReaderError(root / "meta" / "episodes", "no chunk-*/file-*.parquet files")
        episodes = [row for f in files for row in _rows(_parquet(f))]
        table = _parquet(root / "meta" / "tasks.parquet")
        # pandas writes the task text as its index: a "task" column (or an unnamed index).
        text = "task" if "task" in table.column_names else "__index_level_0__"
        if text not in table.column_names or "task_index" not in table.column_names:
            raise ReaderError(
                root / "meta" / "tasks.parquet",
                f"expected columns task_index and task, got {table.column_names}",
            )
        task_rows = [{"task_index": r["task_index"], "task": r[text]} for r in table.to_pylist()]
    by_index = {}
    for row in episodes:
        if "episode_index" not in row:
            raise ReaderError(root / "meta", f"episode row without episode_index: {row}")
        by_index[int(row["episode_index"])] = row
    tasks = {int(r["task_index"]): str(r["task"]) for r in task_rows}
    return LeRobotMeta(root, info, by_index, tasks)


def _matrix(table: pa.Table, key: str, path: Path) -> np.ndarray:
    """A numeric (list) column as float32 [rows, D]."""
    if key not in table.column_names:
        raise ReaderError(path, f"missing column {key!r}; columns: {table.column_names}")
    col = table.column(key).combine_chunks()
    if col.null_count:
        row = int(np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))[0])
        raise ReaderError(path, f"column {key!r} is null", record=row, record_kind=_ROW)
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
        lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
        if len(set(lengths.tolist())) > 1:
            row = int(np.flatnonzero(lengths != lengths[0])[0])
            raise ReaderError(
                path, f"column {key!r} has rows of different lengths", record=row, record_kind=_ROW
            )
        values = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32)
        return values.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), 1)


def _video_frames(path: Path, times: np.ndarray, tol: float, where: str) -> np.ndarray:
    """The decoded frame nearest to each time (seconds): uint8 [N, H, W, 3]."""
    best: list[np.ndarray | None] = [None] * len(times)
    err = np.full(len(times), np.inf)
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            start = float(times.min()) - tol
            if start > 0:
                container.seek(int(start / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is None:
                    raise ReaderError(path, "video frame without a timestamp")
                if frame.time > times.max() + tol:
                    break
                dist = np.abs(times - frame.time)
                better = (dist < err) & (dist <= tol)
                if better.any():
                    img = frame.to_ndarray(format="rgb24")
                    for i in np.flatnonzero(better):
                        best[i], err[i] = img, dist[i]
    except FileNotFoundError:
        raise ReaderError(path, f"missing video ({where})") from None
    except av.FFmpegError as err_:
        raise ReaderError(path, f"cannot decode video ({where}): {err_}") from err_
    missing = np.flatnonzero(~np.isfinite(err))
    if missing.size:
        i = int(missing[0])
        raise ReaderError(
            path,
            f"no frame within {tol:.4f} s of t={times[i]:.4f} s ({where}); "
            f"{missing.size} of {len(times)} frames missing",
        )
    return np.stack(best)


def _parquet_images(table: pa.Table, key: str, rows: np.ndarray, root: Path, path: Path):
    if key not in table.column_names:
        raise ReaderError(path, f"missing image column {key!r}")
    col = table.column(key)
    out = []
    for r in rows.tolist():
        cell = col[r].as_py()
        if not isinstance(cell, dict):
            raise ReaderError(
                path,
                f"{key!r}: expected a {{bytes, path}} struct, got {type(cell).__name__}",
                record=r,
                record_kind=_ROW,
            )
        data = cell.get("bytes")
        if data is None and cell.get("path"):
            file = root / cell["path"]
            if not file.exists():
                raise ReaderError(
                    path, f"{key!r}: image file {file} missing", record=r, record_kind=_ROW
                )
            data = file.read_bytes()
        if data is None:
            raise ReaderError(path, f"{key!r}: no image bytes or path", record=r, record_kind=_ROW)
        out.append(decode_image(data, path, f"{key!r} row {r}"))
    return np.stack(out)


class _TableCache:
    """v3 data files hold many episodes; keep the last one read."""

    def __init__(self):
        self.path, self.table = None, None

    def get(self, path: Path) -> pa.Table:
        if path != self.path:
            self.path, self.table = path, _parquet(path)
        return self.table


def read_lerobot(
    root: str | Path, cfg: LeRobotConfig, episodes: Sequence[int] | None = None
) -> Iterator[Episode]:
    """Validated episodes of a LeRobot dataset (all, or the given episode indices)."""
    meta = load_meta(root)
    if cfg.depth_from_video is None:
        raise ReaderError(
            meta.root,
            "LeRobot datasets carry no depth, and the schema needs "
            "metric depth: pass LeRobotConfig(depth_from_video=DepthFromVideo("
            "estimator=...)) with a monocular depth network (see "
            "vla3d_jax.data.depth_align), or convert recordings that have a depth "
            "sensor (MCAP, RLDS with a depth key) instead",
        )
    features = meta.info["features"]
    for view in cfg.views:
        if features.get(view.key, {}).get("dtype") == "video" and not meta.info.get("video_path"):
            raise ReaderError(
                meta.root / "meta" / "info.json",
                f"{view.key!r} is a video feature but video_path is not set",
            )
        if features.get(view.key, {}).get("dtype") not in ("video", "image"):
            cams = [k for k, f in features.items() if f.get("dtype") in ("video", "image")]
            raise ReaderError(
                meta.root / "meta" / "info.json",
                f"view {view.name!r}: {view.key!r} is not a camera feature; "
                f"camera features: {cams}",
            )
    wanted = sorted(meta.episodes) if episodes is None else list(episodes)
    cache = _TableCache()
    for index in wanted:
        if index not in meta.episodes:
            raise ReaderError(
                meta.root / "meta",
                f"no episode {index}; the dataset has {len(meta.episodes)} episodes",
            )
        yield _episode(meta, cfg, index, cache)


def _field(meta: LeRobotMeta, row: dict, key: str) -> Any:
    if row.get(key) is None:
        raise ReaderError(
            meta.root / "meta", f"episode {row['episode_index']}: the episodes table has no {key!r}"
        )
    return row[key]


def _episode(meta: LeRobotMeta, cfg: LeRobotConfig, index: int, cache: _TableCache) -> Episode:
    row, info, v3 = meta.episodes[index], meta.info, meta.version == "v3.0"
    chunk = index // int(info.get("chunks_size", 1000))
    if v3:
        data_rel = info["data_path"].format(
            chunk_index=_field(meta, row, "data/chunk_index"),
            file_index=_field(meta, row, "data/file_index"),
        )
    else:
        data_rel = info["data_path"].format(episode_chunk=chunk, episode_index=index)
    path = meta.root / data_rel
    table = cache.get(path)
    if "episode_index" in table.column_names:
        mask = pc.equal(table.column("episode_index"), index)
        table = table.filter(mask)
    if "frame_index" not in table.column_names or "timestamp" not in table.column_names:
        raise ReaderError(path, "expected columns frame_index and timestamp")
    table = table.sort_by("frame_index")
    order = table.column("frame_index").to_numpy(zero_copy_only=False)
    steps = len(order)
    if steps == 0:
        raise ReaderError(path, f"no rows for episode {index}")
    if not np.array_equal(order, np.arange(steps)):
        gap = int(np.flatnonzero(order != np.arange(steps))[0])
        raise ReaderError(
            path,
            f"episode {index}: frame_index is not 0..{steps - 1} (missing or "
            f"repeated rows; found {order[gap]})",
            record=gap,
            record_kind=_ROW,
        )
    if "length" in row and int(row["length"]) != steps:
        raise ReaderError(
            path, f"episode {index} has {steps} rows, the episodes table says {row['length']}"
        )
    proprio = (
        _matrix(table, cfg.state_key, path) if cfg.state_key else np.zeros((steps, 0), np.float32)
    )
    if not np.isfinite(proprio).all():
        raise ReaderError(path, f"column {cfg.state_key!r} holds non-finite values")
    names = info["features"].get(cfg.action_key, {}).get("names")
    actions = cfg.actions.apply(
        _matrix(table, cfg.action_key, path), proprio, f"{path} (episode {index})", names
    )

    keep = frame_indices(steps, cfg.frame_stride)
    times = table.column("timestamp").to_numpy(zero_copy_only=False).astype(np.float64)[keep]
    tol = 0.5 / meta.fps if cfg.frame_tolerance_s is None else cfg.frame_tolerance_s
    rgb, depth, scales = [], [], {}
    for view in cfg.views:
        if info["features"][view.key]["dtype"] == "image":
            frames = _parquet_images(table, view.key, keep, meta.root, path)
        else:
            if v3:
                vrel = info["video_path"].format(
                    video_key=view.key,
                    chunk_index=_field(meta, row, f"videos/{view.key}/chunk_index"),
                    file_index=_field(meta, row, f"videos/{view.key}/file_index"),
                )
                offset = float(_field(meta, row, f"videos/{view.key}/from_timestamp"))
            else:
                vrel = info["video_path"].format(
                    episode_chunk=chunk, video_key=view.key, episode_index=index
                )
                offset = 0.0
            frames = _video_frames(
                meta.root / vrel, times + offset, tol, f"episode {index}, {view.key}"
            )
        rgb.append(frames)
        try:
            d, s = estimate_video_depth(frames, cfg.depth_from_video)
        except ValueError as err:
            raise ReaderError(
                path, f"episode {index}, view {view.name!r}: depth estimation failed: {err}"
            ) from err
        depth.append(d)
        scales[view.name] = s.tolist()
    if len({f.shape[1:3] for f in rgb}) > 1:
        raise ReaderError(
            path,
            f"views have different image sizes "
            f"{[f.shape[1:3] for f in rgb]}; resize them before reading",
        )

    instruction = _instruction(meta, row, table, path, index)
    K, c2w = fixed_cameras([v.camera for v in cfg.views], len(keep), path)
    return make_episode(
        path,
        episode_id=f"{meta.root.name}/{index:06d}",
        source=cfg.source or meta.root.name,
        task=instruction,
        instruction=instruction,
        success=bool(cfg.success),
        views=tuple(v.name for v in cfg.views),
        frame_steps=keep,
        rgb=np.stack(rgb, axis=1),
        depth=np.stack(depth, axis=1),
        intrinsics=K,
        cam2world=c2w,
        proprio=proprio,
        actions=actions,
        control_hz=meta.fps,
        metadata={
            "lerobot_version": meta.version,
            "episode_index": index,
            "robot_type": info.get("robot_type"),
            "depth_source": "estimated",
            "depth_scales": scales,
        },
    )


def _instruction(meta: LeRobotMeta, row: dict, table: pa.Table, path: Path, index: int) -> str:
    if "task_index" in table.column_names and meta.tasks:
        task_index = int(table.column("task_index")[0].as_py())
        if task_index not in meta.tasks:
            raise ReaderError(
                path,
                f"episode {index}: task_index {task_index} is not in the "
                f"tasks table ({sorted(meta.tasks)})",
                record=0,
                record_kind=_ROW,
            )
        return meta.tasks[task_index]
    tasks = row.get("tasks") or []
    if not tasks or not str(tasks[0]).strip():
        raise ReaderError(meta.root / "meta", f"episode {index} has no task text")
    return str(tasks[0])
