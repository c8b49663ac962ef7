"""LeRobot reader: build tiny v2.1 and v3.0 datasets (parquet written with pyarrow, mp4 written
with PyAV, one camera as video and one as parquet images), read them back, and check the errors
for joint-space actions, missing depth, missing frames and broken files."""

import json

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from vla3d_jax.data.depth_align import DepthFromVideo
from vla3d_jax.data.readers.common import ActionMapping, CameraSpec, ReaderError
from vla3d_jax.data.readers.lerobot import LeRobotConfig, LeRobotView, load_meta, read_lerobot

H, W, FPS = 48, 64, 10
LENGTHS = (6, 5)
TASKS = ("open the drawer", "stack the blocks")
K = [[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]
TOP, WRIST = "observation.images.top", "observation.images.wrist"


def _frames(seed: int, n: int) -> np.ndarray:
    """A static textured background with a bright square that moves 4 px per frame."""
    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(rng.uniform(0, 200, (H, W)).astype(np.float32), (0, 0), 2)
    out = []
    for t in range(n):
        img = bg.copy()
        img[10:26, 4 + 4 * t : 20 + 4 * t] = 255
        out.append(np.repeat(img.astype(np.uint8)[..., None], 3, -1))
    return np.stack(out)


def _write_mp4(path, frames):
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.options = {"crf": "0", "g": "4"}
        for f in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")))
        container.mux(stream.encode())


def _png(img):
    return cv2.imencode(".png", img[..., ::-1])[1].tobytes()


def _table(ep: int, n: int, start: int, actions: np.ndarray, wrist: np.ndarray) -> pa.Table:
    img_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    return pa.table(
        {
            "observation.state": pa.array(
                np.arange(n * 4, dtype=np.float32).reshape(n, 4).tolist(), pa.list_(pa.float32(), 4)
            ),
            "action": pa.array(actions.tolist(), pa.list_(pa.float32(), actions.shape[1])),
            WRIST: pa.array([{"bytes": _png(f), "path": None} for f in wrist], img_type),
            "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "episode_index": pa.array(np.full(n, ep), pa.int64()),
            "index": pa.array(start + np.arange(n), pa.int64()),
            "task_index": pa.array(np.full(n, ep), pa.int64()),
        }
    )


def _info(version: str, action_dim: int) -> dict:
    v2 = version.startswith("v2")
    return {
        "codebase_version": version,
        "robot_type": "test_arm",
        "fps": FPS,
        "chunks_size": 1000,
        "total_episodes": len(LENGTHS),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        if v2
        else "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        if v2
        else "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            TOP: {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channel"]},
            WRIST: {"dtype": "image", "shape": [H, W, 3], "names": ["height", "width", "channel"]},
            "observation.state": {"dtype": "float32", "shape": [4], "names": None},
            "action": {
                "dtype": "float32",
                "shape": [action_dim],
                "names": [f"joint_{i}" for i in range(action_dim)],
            },
        },
    }


def _actions(seed: int, n: int, dim: int) -> np.ndarray:
    a = np.random.default_rng(seed).uniform(-0.5, 0.5, (n, dim)).astype(np.float32)
    if dim == 7:
        a[:, 6] = np.abs(a[:, 6])
    return a


def build(root, version="v2.1", action_dim=7):
    """Write a two-episode dataset; return {episode: (top frames, wrist frames, actions)}."""
    truth, start, tables = {}, 0, []
    for ep, n in enumerate(LENGTHS):
        truth[ep] = (_frames(ep, n), _frames(10 + ep, n), _actions(ep, n, action_dim))
        tables.append(_table(ep, n, start, truth[ep][2], truth[ep][1]))
        start += n
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(_info(version, action_dim)))
    if version.startswith("v2"):
        lines = [
            {"episode_index": e, "tasks": [TASKS[e]], "length": n} for e, n in enumerate(LENGTHS)
        ]
        (root / "meta" / "episodes.jsonl").write_text("\n".join(map(json.dumps, lines)) + "\n")
        tasks = [{"task_index": i, "task": t} for i, t in enumerate(TASKS)]
        (root / "meta" / "tasks.jsonl").write_text("\n".join(map(json.dumps, tasks)) + "\n")
        for ep, table in enumerate(tables):
            path = root / f"data/chunk-000/episode_{ep:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path)
            _write_mp4(root / f"videos/chunk-000/{TOP}/episode_{ep:06d}.mp4", truth[ep][0])
    else:
        path = root / "data/chunk-000/file-000.parquet"
        path.parent.mkdir(parents=True)
        pq.write_table(pa.concat_tables(tables), path)
        _write_mp4(
            root / f"videos/{TOP}/chunk-000/file-000.mp4",
            np.concatenate([truth[e][0] for e in truth]),
        )
        bounds = np.cumsum((0,) + LENGTHS)
        episodes = pa.table(
            {
                "episode_index": [0, 1],
                "tasks": [[TASKS[0]], [TASKS[1]]],
                "length": list(LENGTHS),
                "data/chunk_index": [0, 0],
                "data/file_index": [0, 0],
                "dataset_from_index": bounds[:-1].tolist(),
                "dataset_to_index": bounds[1:].tolist(),
                f"videos/{TOP}/chunk_index": [0, 0],
                f"videos/{TOP}/file_index": [0, 0],
                f"videos/{TOP}/from_timestamp": (bounds[:-1] / FPS).tolist(),
                f"videos/{TOP}/to_timestamp": (bounds[1:] / FPS).tolist(),
                "stats/action/mean": [[0.0] * action_dim] * 2,
            }
        )
        path = root / "meta/episodes/chunk-000/file-000.parquet"
        path.parent.mkdir(parents=True)
        pq.write_table(episodes, path)
        pq.write_table(
            pa.table({"task_index": [0, 1], "task": list(TASKS)}), root / "meta/tasks.parquet"
        )
    return truth


def _cfg(**kw):
    cam = CameraSpec(cam2world=np.eye(4), intrinsics=K)
    kw.setdefault("depth_from_video", DepthFromVideo(lambda rgb: np.full(rgb.shape[:2], 1.5)))
    kw.setdefault("actions", ActionMapping(raw_is_ee_absolute=True))
    return LeRobotConfig(
        views=(LeRobotView("top", TOP, cam), LeRobotView("wrist", WRIST, cam)), **kw
    )


def _which_frame(decoded: np.ndarray, truth: np.ndarray) -> tuple[int, float]:
    err = np.abs(truth.astype(np.float32) - decoded.astype(np.float32)).mean(axis=(1, 2, 3))
    return int(np.argmin(err)), float(err.min())


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_reads_dataset(tmp_path, version):
    root = tmp_path / "tiny_ds"
    truth = build(root, version)
    meta = load_meta(root)
    assert meta.version == version and sorted(meta.episodes) == [0, 1]
    eps = list(read_lerobot(root, _cfg(frame_stride=2)))
    assert [e.episode_id for e in eps] == ["tiny_ds/000000", "tiny_ds/000001"]
    for ep, e in zip(eps, truth, strict=True):
        top, wrist, actions = truth[e]
        steps = [[0, 2, 4, 5], [0, 2, 4]][e]  # every second step, and always the last
        np.testing.assert_array_equal(ep.frame_steps, steps)
        for f, step in enumerate(steps):
            # The video is lossy (RGB -> YUV 4:2:0), so identify the frame by its content.
            idx, err = _which_frame(ep.rgb[f, 0], top)
            assert idx == step and err < 3.0
            np.testing.assert_array_equal(ep.rgb[f, 1], wrist[step])  # PNG is lossless
        np.testing.assert_array_equal(ep.actions, actions)
        assert ep.proprio.shape == (LENGTHS[e], 4)
        assert ep.instruction == TASKS[e] and ep.control_hz == FPS
        np.testing.assert_allclose(ep.depth, 1.5)
        assert ep.metadata["lerobot_version"] == version
        json.dumps(ep.metadata)  # JSON-able, as the schema asks
    (only,) = read_lerobot(root, _cfg(), episodes=[1])
    assert only.num_steps == LENGTHS[1] and only.num_frames == LENGTHS[1]


def test_joint_space_actions_need_a_mapping(tmp_path):
    root = tmp_path / "joints"
    truth = build(root, action_dim=6)
    with pytest.raises(
        ReaderError,
        match=r"6 dimensions \(the source names its dimensions "
        r"\['joint_0'.*no mapping was given",
    ):
        next(read_lerobot(root, _cfg(actions=ActionMapping())))

    def fk(raw, proprio):  # stands in for the robot's forward kinematics
        return np.concatenate([raw, np.full((len(raw), 1), 0.5, np.float32)], axis=1)

    ep = next(read_lerobot(root, _cfg(actions=ActionMapping(fn=fk))))
    np.testing.assert_array_equal(ep.actions[:, :6], truth[0][2])
    bad = ActionMapping(fn=lambda raw, p: raw)
    with pytest.raises(ReaderError, match=r"must have shape \[6, 7\] after mapping"):
        next(read_lerobot(root, _cfg(actions=bad)))


def test_missing_depth_and_bad_views(tmp_path):
    root = tmp_path / "ds"
    build(root)
    with pytest.raises(ReaderError, match="LeRobot datasets carry no depth"):
        next(read_lerobot(root, _cfg(depth_from_video=None)))
    cam = CameraSpec(cam2world=np.eye(4), intrinsics=K)
    cfg = LeRobotConfig(
        views=(LeRobotView("x", "action", cam),), depth_from_video=_cfg().depth_from_video
    )
    with pytest.raises(ReaderError, match=r"'action' is not a camera feature; camera features: "):
        next(read_lerobot(root, cfg))
    with pytest.raises(ReaderError, match="no episode 7"):
        next(read_lerobot(root, _cfg(), episodes=[7]))
    no_k = LeRobotConfig(
        views=(LeRobotView("top", TOP, CameraSpec(np.eye(4))),),
        depth_from_video=_cfg().depth_from_video,
        actions=ActionMapping(raw_is_ee_absolute=True),
    )
    with pytest.raises(ReaderError, match="no intrinsics"):
        next(read_lerobot(root, no_k))


def test_broken_files_name_file_and_row(tmp_path):
    root = tmp_path / "ds"
    truth = build(root)
    video = root / f"videos/chunk-000/{TOP}/episode_000000.mp4"
    _write_mp4(video, truth[0][0][:3])  # three frames for six rows
    with pytest.raises(
        ReaderError,
        match=r"episode_000000\.mp4: no frame within 0\.0500 s of "
        r"t=0\.3000 s \(episode 0, observation\.images\.top\); 3 of 6 frames",
    ):
        next(read_lerobot(root, _cfg()))
    video.write_bytes(b"not a video at all")
    with pytest.raises(ReaderError, match=r"episode_000000\.mp4: cannot decode video"):
        next(read_lerobot(root, _cfg()))
    video.unlink()
    with pytest.raises(ReaderError, match=r"episode_000000\.mp4: missing video"):
        next(read_lerobot(root, _cfg()))

    data = root / "data/chunk-000/episode_000001.parquet"
    table = pq.read_table(data)
    pq.write_table(pa.concat_tables([table.slice(0, 2), table.slice(3)]), data)  # drop row 2
    with pytest.raises(
        ReaderError,
        match=r"episode_000001\.parquet, episode row 2: episode 1: "
        r"frame_index is not 0\.\.3",
    ):
        next(read_lerobot(root, _cfg(), episodes=[1]))
    data.write_bytes(b"PAR1garbage")
    with pytest.raises(ReaderError, match=r"episode_000001\.parquet: unreadable parquet"):
        next(read_lerobot(root, _cfg(), episodes=[1]))
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps(dict(info, codebase_version="v1.6")))
    with pytest.raises(ReaderError, match=r"info\.json: codebase_version 'v1.6'"):
        load_meta(root)
