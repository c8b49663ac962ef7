"""What the real-data readers share: the error they raise, fixed camera specs, the mapping from a
source's raw actions to our 7-DoF targets, image decoding (encoded files and ROS 2 image
messages), and episode assembly with validation.

Every reader returns `vla3d_jax.data.schema.Episode`s that passed `validate()`; anything wrong
with the input raises `ReaderError`, which names the file and the record (message, row, frame)
at fault. Nothing is ever replaced by zeros.
"""

import dataclasses
import struct
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vla3d_jax.data.schema import ACTION_SIZE, Episode, ObjectRef, SchemaError

# (raw actions [T, A], proprio [T, P]) -> 7-DoF absolute end-effector targets [T, 7].
ActionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class ReaderError(ValueError):
    """Input that a reader cannot turn into a valid episode. The message names the file, the
    topic or key where there is one, and the record (message, row, frame) at fault."""

    def __init__(
        self,
        path: str | Path,
        message: str,
        *,
        topic: str | None = None,
        record: int | None = None,
        record_kind: str = "record",
    ):
        self.path, self.topic, self.record = str(path), topic, record
        where = [self.path]
        if topic is not None:
            where.append(f"topic {topic!r}")
        if record is not None:
            where.append(f"{record_kind} {record}")
        super().__init__(f"{', '.join(where)}: {message}")


def _matrix(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    x = np.asarray(value, np.float64)
    if x.shape != shape or not np.isfinite(x).all():
        raise ValueError(f"{name}: expected a finite {shape[0]}x{shape[1]} matrix, got {value!r}")
    return x.astype(np.float32)


@dataclasses.dataclass(frozen=True, eq=False)
class CameraSpec:
    """A camera whose pose does not change during the episode (TF trees are out of scope: give
    the calibrated cam2world of each view). `intrinsics` may be None where the source carries
    its own (a CameraInfo topic); cam2world follows `vla3d_jax.geometry` (OpenCV axes)."""

    cam2world: Any  # [4, 4] rigid transform, camera frame -> world frame
    intrinsics: Any = None  # [3, 3] K, or None when the source provides it

    def __post_init__(self):
        c2w = _matrix("cam2world", self.cam2world, (4, 4))
        rot = c2w[:3, :3].astype(np.float64)
        if not np.allclose(c2w[3], [0, 0, 0, 1], atol=1e-5) or not np.allclose(
            rot.T @ rot, np.eye(3), atol=1e-3
        ):
            raise ValueError(f"cam2world: expected a rigid transform, got {self.cam2world!r}")
        object.__setattr__(self, "cam2world", c2w)
        if self.intrinsics is not None:
            K = _matrix("intrinsics", self.intrinsics, (3, 3))
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise ValueError(f"intrinsics: focal lengths must be positive, got {K.tolist()}")
            object.__setattr__(self, "intrinsics", K)


@dataclasses.dataclass(frozen=True)
class ActionMapping:
    """How a source's raw action vectors become our actions: 7-DoF absolute end-effector targets
    (xyz metres, extrinsic XYZ Euler radians, gripper opening in [0, 1]).

    Most datasets record something else (joint positions, end-effector deltas, a gripper in
    [-1, 1]); then give `fn`. Only say `raw_is_ee_absolute=True` when the raw vectors already
    follow our convention: the reader cannot tell a 7-joint command from a 7-DoF pose.
    """

    fn: ActionFn | None = None  # (raw [T, A], proprio [T, P]) -> [T, 7]; wins over the flag
    raw_is_ee_absolute: bool = False  # raw actions already are [x, y, z, rx, ry, rz, gripper]

    def apply(
        self, raw: np.ndarray, proprio: np.ndarray, path: str | Path, names: Any = None
    ) -> np.ndarray:
        """Map raw [T, A] actions to [T, 7] float32; raise ReaderError naming `path`."""
        if self.fn is None and not self.raw_is_ee_absolute:
            hint = f" (the source names its dimensions {names})" if names else ""
            raise ReaderError(
                path,
                f"raw actions have {raw.shape[-1]} dimensions{hint} and no mapping was given: "
                "pass ActionMapping(fn=...) converting them to 7-DoF absolute end-effector "
                "targets, or ActionMapping(raw_is_ee_absolute=True) if they already are",
            )
        out = raw if self.fn is None else self.fn(raw, proprio)
        out = np.asarray(out, np.float32)
        if out.shape != (raw.shape[0], ACTION_SIZE):
            raise ReaderError(
                path,
                f"actions must have shape [{raw.shape[0]}, {ACTION_SIZE}] after mapping, "
                f"got {list(out.shape)}",
            )
        bad = np.argwhere(~np.isfinite(out))
        if bad.size:
            raise ReaderError(path, f"non-finite action at step {bad[0][0]}", record_kind="step")
        grip = out[:, 6]
        if (grip < 0).any() or (grip > 1).any():
            step = int(np.argmax((grip < 0) | (grip > 1)))
            raise ReaderError(
                path,
                f"gripper (action dimension 6) must lie in [0, 1], got {grip[step]} "
                "(map it with ActionMapping(fn=...))",
                record=step,
                record_kind="step",
            )
        return out


def message_error(path: str | Path, topic: str, index: int, text: str) -> ReaderError:
    """A ReaderError naming the topic and the message (its index on the topic, in file order)."""
    return ReaderError(path, text, topic=topic, record=index, record_kind="message")


def decode_image(data: bytes, path: str | Path, where: str) -> np.ndarray:
    """Decode JPEG/PNG bytes to RGB uint8 [H, W, 3] (grey and RGBA are converted)."""
    buf = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None:
        raise ReaderError(path, f"{where}: cannot decode {len(data)} bytes as a JPEG/PNG image")
    if img.dtype != np.uint8:
        raise ReaderError(path, f"{where}: expected an 8-bit colour image, got {img.dtype}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=-1)
    code = {3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}.get(img.shape[2])
    if code is None:
        raise ReaderError(path, f"{where}: unsupported channel count {img.shape[2]}")
    return cv2.cvtColor(img, code)


def decode_depth_png(data: bytes, scale: float, path: str | Path, where: str) -> np.ndarray:
    """Decode a 16-bit single-channel PNG to metres ([H, W] float32, 0 -> inf = no return)."""
    buf = np.frombuffer(data, np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None or img.ndim != 2 or img.dtype != np.uint16:
        got = "undecodable bytes" if img is None else f"{img.dtype} {list(img.shape)}"
        raise ReaderError(path, f"{where}: expected a 16-bit single-channel PNG, got {got}")
    return depth_from_units(img, scale)


def depth_from_units(raw: np.ndarray, scale: float) -> np.ndarray:
    """Raw depth (any numeric dtype) times `scale` metres; 0, NaN -> inf (no return)."""
    depth = raw.astype(np.float32) * np.float32(scale)
    depth[~(depth > 0) & ~np.isinf(depth)] = np.inf  # 0, NaN (negatives are checked by callers)
    return depth


def frame_indices(num_steps: int, stride: int) -> np.ndarray:
    """Steps 0, stride, 2*stride, ... and always the last step (the goal frame): int32 [F]."""
    if stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {stride}")
    idx = np.arange(0, num_steps, stride)
    if idx[-1] != num_steps - 1:
        idx = np.append(idx, num_steps - 1)
    return idx.astype(np.int32)


def fixed_cameras(
    cameras: Sequence[CameraSpec], frames: int, path: str | Path
) -> tuple[np.ndarray, np.ndarray]:
    """Stack per-view fixed cameras to intrinsics [F, V, 3, 3] and cam2world [F, V, 4, 4]."""
    for i, cam in enumerate(cameras):
        if cam.intrinsics is None:
            raise ReaderError(path, f"view {i}: the source has no intrinsics; give CameraSpec(K)")
    K = np.stack([c.intrinsics for c in cameras])
    c2w = np.stack([c.cam2world for c in cameras])
    return np.broadcast_to(K, (frames, *K.shape)).copy(), np.broadcast_to(
        c2w, (frames, *c2w.shape)
    ).copy()


def make_episode(path: str | Path, **fields: Any) -> Episode:
    """Build an Episode and validate it; a schema problem becomes a ReaderError naming `path`."""
    fields.setdefault("objects", ())
    fields["objects"] = tuple(
        o if isinstance(o, ObjectRef) else ObjectRef(str(o)) for o in fields["objects"]
    )
    if isinstance(fields.get("metadata"), Mapping):
        fields["metadata"] = dict(fields["metadata"])
    try:
        return Episode(**fields).validate()
    except SchemaError as err:
        raise ReaderError(path, str(err)) from err


# ROS 2 image messages (sensor_msgs/Image encodings -> channels, OpenCV conversion to RGB).
_COLOUR = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}
_DEPTH = {"16uc1": ("u2", 1e-3), "mono16": ("u2", 1e-3), "32fc1": ("f4", 1.0)}


def ros_colour_image(msg: Any, schema: str, path: Path, topic: str, index: int) -> np.ndarray:
    """RGB uint8 [H, W, 3] from a decoded sensor_msgs/Image or CompressedImage (`schema` is the
    message type name); a buffer that does not match its encoding raises."""
    if schema.endswith("CompressedImage"):
        return decode_image(bytes(msg.data), path, f"topic {topic!r} message {index}")
    enc = str(msg.encoding).lower()
    if enc not in _COLOUR:
        kind = "a depth encoding" if enc in _DEPTH else "not supported"
        raise message_error(
            path,
            topic,
            index,
            f"colour image encoding {msg.encoding!r} is {kind}; expected one of {sorted(_COLOUR)}",
        )
    channels, code = _COLOUR[enc]
    img = _ros_pixels(msg, np.uint8, channels, (path, topic, index))
    return img.copy() if code is None else cv2.cvtColor(img, code)


def ros_depth_image(msg: Any, schema: str, path: Path, topic: str, index: int) -> np.ndarray:
    """Metres float32 [H, W] (inf = no return) from a decoded depth sensor_msgs/Image (16UC1 /
    mono16 millimetres, 32FC1 metres) or CompressedImage (16-bit PNG, compressedDepth)."""
    if schema.endswith("CompressedImage"):
        fmt, data = str(msg.format).lower(), bytes(msg.data)
        if "compresseddepth" not in fmt:
            return decode_depth_png(data, 1e-3, path, f"topic {topic!r} message {index}")
        # compressed_depth_image_transport: a 12-byte header (format, quantA, quantB), then a PNG
        # of millimetres (16UC1) or of quantised inverse depth (32FC1).
        raw = None
        if len(data) > 12:
            raw = cv2.imdecode(np.frombuffer(data[12:], np.uint8), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
            raise message_error(
                path, topic, index, "compressedDepth payload is not header + 16-bit PNG"
            )
        if "32fc1" not in fmt:
            return depth_from_units(raw, 1e-3)
        _, quant_a, quant_b = struct.unpack("<iff", data[:12])
        with np.errstate(divide="ignore"):
            return depth_from_units(np.where(raw > 0, quant_a / (raw - quant_b), 0), 1.0)
    enc = str(msg.encoding).lower()
    if enc not in _DEPTH:
        raise message_error(
            path,
            topic,
            index,
            f"depth image encoding {msg.encoding!r}: expected 16UC1 / "
            "mono16 (millimetres) or 32FC1 (metres)",
        )
    dtype, scale = _DEPTH[enc]
    order = ">" if msg.is_bigendian else "<"
    raw = _ros_pixels(msg, np.dtype(dtype).newbyteorder(order), 1, (path, topic, index))
    if (raw < 0).any():
        raise message_error(path, topic, index, f"negative depth {raw.min()}")
    return depth_from_units(raw, scale)


def _ros_pixels(msg: Any, dtype, channels: int, where: tuple) -> np.ndarray:
    """The [H, W(, C)] array of a sensor_msgs/Image, checking step and size against encoding."""
    h, w, step, data = int(msg.height), int(msg.width), int(msg.step), bytes(msg.data)
    row = w * channels * np.dtype(dtype).itemsize
    if h < 1 or w < 1 or step < row or len(data) < step * h:
        raise message_error(
            *where,
            f"encoding {msg.encoding!r} at {w}x{h} needs rows of {row} bytes "
            f"({h * row} in all); the message has step {step} and {len(data)} bytes "
            "(mislabelled encoding?)",
        )
    rows = np.frombuffer(data[: step * h], np.uint8).reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w, channels)
    return img[..., 0] if channels == 1 else img
