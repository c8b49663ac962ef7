"""ROS 2 recordings in MCAP files (one file = one episode), decoded with mcap-ros2-support.

Topics, per view: colour (`sensor_msgs/Image` rgb8 / bgr8 / rgba8 / bgra8 / mono8, or
`CompressedImage` jpeg / png), depth (`Image` 16UC1 or mono16 in millimetres, 32FC1 in metres, or
`CompressedImage` 16-bit png in millimetres / compressedDepth; 0 and NaN -> inf = no return) and
optionally `CameraInfo` (K). Joints from `sensor_msgs/JointState` (positions -> proprio). Actions
from a topic carrying a numeric array (`data`, e.g. std_msgs/Float64MultiArray, or JointState
`position`, or any message through `action_message_fn`), or from the next step's proprio; either
way through `ActionMapping` to 7-DoF targets. The instruction is a config string or the text of a
std_msgs/String topic.

Time and alignment: a message's time is its header stamp (`time_source="header"`, where it has a
header with a non-zero stamp) or its log time. Control steps are the action messages (or the
joint states when actions come from the next proprio); each step takes the nearest joint state
within `tolerance_s`. Steps before the first or after the last joint state are trimmed (counted
in `metadata["trimmed_steps"]`); a gap in the middle is an error. Frames are the first view's
colour messages; each takes the nearest step and the nearest message of every other colour and
depth topic within `tolerance_s`, and the latest CameraInfo (K is static). A frame without a
step or a partner inside the tolerance is dropped and counted per reason in
`metadata["dropped_frames"]` (with `missing_frames="error"` it raises instead); of several frames
on one step (camera faster than control) the one nearest in time is kept, the others are counted
as dropped. Images are decoded for the kept frames only (so a bad image in a dropped frame is not
reported).

Extrinsics are a fixed cam2world per view from the config: TF trees are out of scope.
A truncated or corrupt file raises ReaderError naming the last complete message (or, with
`allow_truncated=True`, keeps what was read and says so in `metadata["truncated"]`).
"""

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.reader import NonSeekingReader
from mcap_ros2.decoder import DecoderFactory

from vla3d_jax.data.depth_align import DepthFromVideo, estimate_video_depth
from vla3d_jax.data.readers.common import (
    ActionMapping,
    CameraSpec,
    ReaderError,
    make_episode,
    message_error,
    ros_colour_image,
    ros_depth_image,
)
from vla3d_jax.data.schema import Episode


@dataclasses.dataclass(frozen=True)
class McapView:
    """The topics of one camera."""

    name: str  # view name in the episode
    rgb_topic: str  # sensor_msgs/Image or CompressedImage
    camera: CameraSpec  # fixed cam2world; its intrinsics serve when there is no CameraInfo
    depth_topic: str | None = None  # None: estimated (McapConfig.depth_from_video)
    camera_info_topic: str | None = None  # sensor_msgs/CameraInfo; None: camera.intrinsics


@dataclasses.dataclass(frozen=True)
class McapConfig:
    """Which topics hold what, and how they are aligned in time."""

    views: tuple[McapView, ...]
    joint_topic: str  # sensor_msgs/JointState
    joint_names: tuple[str, ...] | None = None  # order and subset; None: as in the first message
    action_topic: str | None = None  # a numeric-array message per control step
    action_from_next_proprio: bool = False  # actions[t] = proprio[t + 1] (last step: its own)
    action_message_fn: Callable[[Any], Sequence[float]] | None = None  # message -> raw vector
    actions: ActionMapping = ActionMapping()  # raw vectors -> 7-DoF absolute targets
    instruction: str | None = None  # the instruction, or
    instruction_topic: str | None = None  # a std_msgs/String topic holding it
    tolerance_s: float = 0.02  # how far apart in time two messages may be to be paired
    time_source: Literal["header", "log"] = "header"
    missing_frames: Literal["drop", "error"] = "drop"
    allow_truncated: bool = False  # keep what a truncated file holds instead of raising
    depth_from_video: DepthFromVideo | None = None  # for views without a depth topic
    frame_stride: int = 1  # keep every k-th aligned frame (and always the last)
    source: str = "mcap"  # Episode.source
    task: str = ""  # Episode.task
    success: bool = True
    episode_id: str | None = None  # None: the file's stem

    def __post_init__(self):
        if not self.views:
            raise ValueError("views: expected at least one McapView")
        if (self.action_topic is None) == (not self.action_from_next_proprio):
            raise ValueError("give exactly one of action_topic and action_from_next_proprio=True")
        if (self.instruction is None) == (self.instruction_topic is None):
            raise ValueError("give exactly one of instruction and instruction_topic")
        if self.time_source not in ("header", "log"):
            raise ValueError(f"time_source must be 'header' or 'log', got {self.time_source!r}")
        if self.missing_frames not in ("drop", "error"):
            raise ValueError(
                f"missing_frames must be 'drop' or 'error', got {self.missing_frames!r}"
            )
        if not self.tolerance_s > 0 or self.frame_stride < 1:
            raise ValueError(
                f"need tolerance_s > 0 and frame_stride >= 1, got "
                f"{self.tolerance_s}, {self.frame_stride}"
            )

    def topics(self) -> set[str]:
        names = {self.joint_topic, self.action_topic, self.instruction_topic}
        for v in self.views:
            names |= {v.rgb_topic, v.depth_topic, v.camera_info_topic}
        return names - {None}


@dataclasses.dataclass
class _Topic:
    """Messages of one topic in file order: times (ns), schema name, decoded messages."""

    name: str
    schema: str = ""
    times: list[int] = dataclasses.field(default_factory=list)
    msgs: list[Any] = dataclasses.field(default_factory=list)

    def sorted(self) -> tuple[np.ndarray, np.ndarray]:
        """Times [N] in seconds sorted, and the file-order message index of each."""
        t = np.asarray(self.times, np.int64)
        order = np.argsort(t, kind="stable")
        return (t[order] * 1e-9).astype(np.float64), order


def _stamp(msg: Any, log_time: int, source: str) -> int:
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if source == "header" and stamp is not None:
        ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
        if ns > 0:
            return ns
    return int(log_time)


def _collect(path: Path, cfg: McapConfig) -> tuple[dict[str, _Topic], str | None]:
    """Decode every message of the wanted topics in one pass over the file."""
    wanted = cfg.topics()
    topics = {name: _Topic(name) for name in wanted}
    factory, decoders, seen = DecoderFactory(), {}, set()
    last, count, truncated = None, 0, None
    with open(path, "rb") as stream:
        reader = NonSeekingReader(stream, validate_crcs=True)
        it = reader.iter_messages(log_time_order=False)
        while True:
            try:
                schema, channel, message = next(it)
            except StopIteration:
                break
            except Exception as err:  # noqa: BLE001 - any parse failure means a broken file
                what = f"{type(err).__name__}: {err}".rstrip(": ")
                if last is None:
                    raise ReaderError(
                        path,
                        f"truncated or corrupt before any message of the "
                        f"wanted topics ({count} messages read; {what})",
                    ) from err
                if not cfg.allow_truncated:
                    raise message_error(
                        path,
                        last[0],
                        last[1],
                        f"the file breaks off after this message (truncated or corrupt; "
                        f"{count} messages read; {what}); allow_truncated=True keeps them",
                    ) from err
                truncated = f"after {count} messages ({what})"
                break
            count += 1
            seen.add(channel.topic)
            if channel.topic not in wanted:
                continue
            topic = topics[channel.topic]
            index = len(topic.msgs)
            last = (channel.topic, index)
            if channel.id not in decoders:
                try:
                    decoders[channel.id] = factory.decoder_for(channel.message_encoding, schema)
                except Exception as err:  # noqa: BLE001
                    raise ReaderError(path, f"bad schema: {err}", topic=channel.topic) from err
            decode = decoders[channel.id]
            if decode is None:
                raise ReaderError(
                    path,
                    f"not a ROS 2 (cdr) message: encoding {channel.message_encoding!r}",
                    topic=channel.topic,
                )
            try:
                msg = decode(message.data)
            except Exception as err:  # noqa: BLE001 - the CDR decoder raises many kinds
                raise message_error(
                    path, channel.topic, index, f"cannot decode as {schema.name}: {err}"
                ) from err
            topic.schema = schema.name
            topic.times.append(_stamp(msg, message.log_time, cfg.time_source))
            topic.msgs.append(msg)
    empty = sorted(n for n, t in topics.items() if not t.msgs)
    if empty:
        raise ReaderError(
            path, f"no messages on topics {empty}; topics in the file: {sorted(seen)}"
        )
    return topics, truncated


def _nearest(times: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the sorted `times` nearest to t, and the distance."""
    i = int(np.clip(np.searchsorted(times, t), 1, len(times) - 1)) if len(times) > 1 else 0
    if len(times) > 1 and abs(times[i - 1] - t) <= abs(times[i] - t):
        i -= 1
    return i, abs(float(times[i]) - t)


def _vector(msg: Any, cfg: McapConfig, path: Path, topic: str, index: int) -> list[float]:
    if cfg.action_message_fn is not None:
        return list(cfg.action_message_fn(msg))
    for field in ("data", "position"):
        if hasattr(msg, field):
            return list(getattr(msg, field))
    raise message_error(
        path,
        topic,
        index,
        f"no numeric 'data' or 'position' field (fields: "
        f"{list(getattr(msg, '__slots__', []))}); pass action_message_fn",
    )


def _joints(topic: _Topic, cfg: McapConfig, path: Path) -> np.ndarray:
    """Positions of `cfg.joint_names` (or the first message's names) per message: [N, P]."""
    names = list(cfg.joint_names or topic.msgs[0].name)
    out = np.empty((len(topic.msgs), len(names)), np.float32)
    for i, msg in enumerate(topic.msgs):
        have = list(msg.name)
        if cfg.joint_names is None and have != names:
            raise message_error(
                path,
                topic.name,
                i,
                f"joint names {have} differ from the first message's "
                f"{names}; give McapConfig.joint_names",
            )
        missing = sorted(set(names) - set(have))
        if missing or len(msg.position) != len(have):
            raise message_error(
                path,
                topic.name,
                i,
                f"missing joints {missing} or {len(msg.position)} positions for {len(have)} names",
            )
        pos = dict(zip(have, msg.position, strict=True))
        out[i] = [pos[n] for n in names]
    bad = np.argwhere(~np.isfinite(out))
    if bad.size:
        raise message_error(path, topic.name, int(bad[0][0]), "non-finite joint position")
    return out


def _steps(topics: dict[str, _Topic], cfg: McapConfig, path: Path):
    """Control-step times [T] (s), proprio [T, P], raw actions [T, A], trimmed step count."""
    tol, jt = cfg.tolerance_s, topics[cfg.joint_topic]
    j_times, j_order = jt.sorted()
    joints = _joints(jt, cfg, path)[j_order]
    if cfg.action_topic is None:
        return j_times, joints, np.concatenate([joints[1:], joints[-1:]]), 0
    at = topics[cfg.action_topic]
    a_times, a_order = at.sorted()
    raw = [_vector(at.msgs[i], cfg, path, at.name, int(i)) for i in a_order]
    for k, vec in enumerate(raw):
        if len(vec) != len(raw[0]):
            raise message_error(
                path,
                at.name,
                int(a_order[k]),
                f"action has {len(vec)} values, the first one {len(raw[0])}",
            )
    inside = np.flatnonzero((a_times >= j_times[0] - tol) & (a_times <= j_times[-1] + tol))
    if inside.size == 0:
        raise ReaderError(
            path, f"no action lies within {tol} s of the joint states' time span", topic=at.name
        )
    lo, hi = int(inside[0]), int(inside[-1]) + 1
    proprio = np.empty((hi - lo, joints.shape[1]), np.float32)
    for k in range(lo, hi):
        i, dist = _nearest(j_times, a_times[k])
        if dist > tol:
            raise message_error(
                path,
                at.name,
                int(a_order[k]),
                f"no joint state within {tol} s of this action (nearest "
                f"{dist:.3f} s away): a gap in {cfg.joint_topic!r}",
            )
        proprio[k - lo] = joints[i]
    raw_arr = np.asarray(raw[lo:hi], np.float32)
    return a_times[lo:hi], proprio, raw_arr, len(raw) - (hi - lo)


def _frames(topics, cfg: McapConfig, step_times: np.ndarray, path: Path):
    """Aligned frames: {step: (time, {topic: file-order message index})}, dropped counts."""
    tol, ref = cfg.tolerance_s, cfg.views[0].rgb_topic
    partners = [v.rgb_topic for v in cfg.views[1:]] + [v.depth_topic for v in cfg.views]
    partners = {t: topics[t].sorted() for t in partners if t is not None}
    r_times, r_order = topics[ref].sorted()
    chosen, dropped = {}, {}
    for k, t in enumerate(r_times):
        step, dist = _nearest(step_times, t)
        match, reason = {ref: int(r_order[k])}, None
        if dist > tol:
            reason = "no control step"
        for topic, (times, order) in partners.items():
            if reason is None:
                i, d = _nearest(times, t)
                reason = f"no message on {topic}" if d > tol else None
                match[topic] = int(order[i])
        if reason is not None and cfg.missing_frames == "error":
            raise message_error(
                path,
                ref,
                int(r_order[k]),
                f"{reason} within {tol} s of this frame (missing_frames='error')",
            )
        if reason is None and step in chosen:
            reason = "second frame on one control step"
            if dist < chosen[step][0]:  # keep the frame nearest in time to the step
                chosen[step] = (dist, t, match)
        if reason is not None:
            dropped[reason] = dropped.get(reason, 0) + 1
            continue
        chosen[step] = (dist, t, match)
    if not chosen:
        raise ReaderError(path, f"no frame could be aligned within {tol} s ({dropped})", topic=ref)
    return {s: chosen[s][1:] for s in sorted(chosen)}, dropped


def _intrinsics(topic: _Topic, frame_times: list[float], hw, path: Path) -> list[np.ndarray]:
    """K of the latest CameraInfo at or before each frame time (the first one before that)."""
    times, order = topic.sorted()
    out = []
    for t in frame_times:
        index = int(order[max(int(np.searchsorted(times, t, side="right")) - 1, 0)])
        msg = topic.msgs[index]
        K = np.asarray(msg.k, np.float32).reshape(3, 3)
        if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise message_error(
                path, topic.name, index, f"K is not a calibrated camera matrix: {K.tolist()}"
            )
        if (msg.height, msg.width) not in ((0, 0), tuple(hw)):
            raise message_error(
                path,
                topic.name,
                index,
                f"CameraInfo is for {msg.width}x"
                f"{msg.height} images, the colour images are {hw[1]}x{hw[0]}",
            )
        out.append(K)
    return out


def read_mcap(path: str | Path, cfg: McapConfig) -> Episode:
    """Read one ROS 2 MCAP recording as a validated Episode (see the module docstring for how
    messages are aligned and what is dropped); raise ReaderError on bad input."""
    path = Path(path)
    if not path.is_file():
        raise ReaderError(path, "no such file")
    topics, truncated = _collect(path, cfg)
    step_times, proprio, raw, trimmed = _steps(topics, cfg, path)
    actions = cfg.actions.apply(raw, proprio, path)
    frames, dropped = _frames(topics, cfg, step_times, path)
    steps = list(frames)
    keep = [steps[i] for i in range(0, len(steps), cfg.frame_stride)]
    keep = keep if keep[-1] == steps[-1] else keep + [steps[-1]]

    rgb, depth, K, sources, scales = [], [], [], [], {}
    for view in cfg.views:
        ct = topics[view.rgb_topic]
        imgs = np.stack(
            [
                ros_colour_image(ct.msgs[i], ct.schema, path, ct.name, i)
                for i in (frames[s][1][view.rgb_topic] for s in keep)
            ]
        )
        if imgs.shape[1:3] != (rgb[0].shape[1:3] if rgb else imgs.shape[1:3]):
            raise ReaderError(
                path,
                f"view {view.name!r} images are {list(imgs.shape[1:3])}, the "
                f"first view's {list(rgb[0].shape[1:3])}",
                topic=ct.name,
            )
        rgb.append(imgs)
        if view.depth_topic is not None:
            dt = topics[view.depth_topic]
            idx = [frames[s][1][view.depth_topic] for s in keep]
            d = np.stack([ros_depth_image(dt.msgs[i], dt.schema, path, dt.name, i) for i in idx])
            if d.shape != imgs.shape[:3]:
                raise ReaderError(
                    path,
                    f"depth images are {list(d.shape[1:])}, colour images "
                    f"{list(imgs.shape[1:3])}: register depth to the colour "
                    "camera (e.g. an aligned-depth topic)",
                    topic=dt.name,
                )
            sources.append("sensor")
        elif cfg.depth_from_video is not None:
            try:
                d, s = estimate_video_depth(imgs, cfg.depth_from_video)
            except ValueError as err:
                raise ReaderError(
                    path,
                    f"view {view.name!r}: depth estimation failed: {err}",
                    topic=view.rgb_topic,
                ) from err
            scales[view.name] = s.tolist()
            sources.append("estimated")
        else:
            raise ReaderError(
                path, f"view {view.name!r} has no depth_topic and no depth_from_video estimator"
            )
        depth.append(d)
        if view.camera_info_topic is not None:
            info = topics[view.camera_info_topic]
            K.append(_intrinsics(info, [frames[s][0] for s in keep], imgs.shape[1:3], path))
        elif view.camera.intrinsics is not None:
            K.append([view.camera.intrinsics] * len(keep))
        else:
            raise ReaderError(
                path, f"view {view.name!r}: no camera_info_topic and no CameraSpec.intrinsics"
            )
    instruction = cfg.instruction
    if cfg.instruction_topic is not None:
        texts = {str(m.data).strip() for m in topics[cfg.instruction_topic].msgs}
        if len(texts) != 1 or not next(iter(texts)):
            raise ReaderError(
                path,
                f"expected one non-empty instruction, got {sorted(texts)} "
                "(split the recording per instruction)",
                topic=cfg.instruction_topic,
            )
        instruction = texts.pop()
    c2w = np.stack([v.camera.cam2world for v in cfg.views])
    dt_med = float(np.median(np.diff(step_times))) if len(step_times) > 1 else 0.0
    return make_episode(
        path,
        episode_id=cfg.episode_id or path.stem,
        source=cfg.source,
        task=cfg.task,
        instruction=instruction,
        success=bool(cfg.success),
        views=tuple(v.name for v in cfg.views),
        frame_steps=np.asarray(keep, np.int32),
        rgb=np.stack(rgb, axis=1),
        depth=np.stack(depth, axis=1),
        intrinsics=np.asarray(K, np.float32).transpose(1, 0, 2, 3),
        cam2world=np.broadcast_to(c2w, (len(keep), *c2w.shape)).copy(),
        proprio=proprio,
        actions=actions,
        control_hz=1.0 / dt_med if dt_med > 0 else 1.0,
        metadata={
            "file": path.name,
            "time_source": cfg.time_source,
            "trimmed_steps": trimmed,
            "dropped_frames": dropped,
            "truncated": truncated,
            "depth_source": sources,
            "depth_scales": scales,
            "start_time_s": float(step_times[0]),
        },
    )
