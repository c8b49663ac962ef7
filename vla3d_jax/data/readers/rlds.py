"""RLDS / Open X-Embodiment episodes from TFRecord files, without TensorFlow.

TFDS writes one episode per record: a `tf.train.Example` whose keys flatten the nested steps
(`steps/observation/image` holds one encoded image per step, `steps/action` T*A floats, ...).
`tf.train.SequenceExample` (per-step feature lists plus a context) is read too. The protobuf
classes are built at run time from a descriptor written here, in a private pool, so neither
TensorFlow nor its compiled `_pb2` modules are needed (and a TensorFlow in the same process does
not clash). Grain 0.2.19's TFRecord source checks no CRCs, so the framing is read here, with the
masked CRC32C of both length and payload verified (google-crc32c when installed, else a slower
pure-Python table).

Each episode is checked: `is_first` must mark exactly step 0 and `is_last` exactly the final
step where those keys exist, per-step features must have T entries, and intrinsics/extrinsics
come from the config (OXE carries no calibration). Depth comes from a depth key (16-bit PNG or a
float list) or from `DepthFromVideo`; otherwise the reader raises.
"""

import dataclasses
import gzip
import struct
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from vla3d_jax.data.depth_align import DepthFromVideo, estimate_video_depth
from vla3d_jax.data.readers.common import (
    ActionMapping,
    CameraSpec,
    ReaderError,
    decode_depth_png,
    decode_image,
    depth_from_units,
    fixed_cameras,
    frame_indices,
    make_episode,
)
from vla3d_jax.data.schema import Episode

# --------------------------------------------------------------------------- protobuf classes


def _build_example_classes() -> dict[str, type]:
    """Message classes of TensorFlow's example.proto / feature.proto, from a descriptor."""
    T = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="vla3d_tf_example.proto", package="tensorflow", syntax="proto3"
    )
    # (message, field, number, scalar type or message name ("map:X" = map<string, X>), repeated)
    spec = [
        ("BytesList", "value", 1, T.TYPE_BYTES, True),
        ("FloatList", "value", 1, T.TYPE_FLOAT, True),
        ("Int64List", "value", 1, T.TYPE_INT64, True),
        ("Feature", "bytes_list", 1, "BytesList", False),
        ("Feature", "float_list", 2, "FloatList", False),
        ("Feature", "int64_list", 3, "Int64List", False),
        ("Features", "feature", 1, "map:Feature", True),
        ("Example", "features", 1, "Features", False),
        ("FeatureList", "feature", 1, "Feature", True),
        ("FeatureLists", "feature_list", 1, "map:FeatureList", True),
        ("SequenceExample", "context", 1, "Features", False),
        ("SequenceExample", "feature_lists", 2, "FeatureLists", False),
    ]
    messages = {}
    for name, field_name, number, kind, repeated in spec:
        if name not in messages:
            messages[name] = fdp.message_type.add(name=name)
        msg = messages[name]
        label = T.LABEL_REPEATED if repeated else T.LABEL_OPTIONAL
        field = msg.field.add(name=field_name, number=number, label=label)
        if isinstance(kind, int):
            field.type = kind
            continue
        field.type = T.TYPE_MESSAGE
        field.type_name = f".tensorflow.{kind}"
        if kind.startswith("map:"):  # a map is a repeated nested Entry {key, value} message
            entry = msg.nested_type.add(name=field_name.title().replace("_", "") + "Entry")
            entry.options.map_entry = True
            entry.field.add(name="key", number=1, type=T.TYPE_STRING, label=T.LABEL_OPTIONAL)
            value = entry.field.add(name="value", number=2, type=T.TYPE_MESSAGE)
            value.label, value.type_name = T.LABEL_OPTIONAL, f".tensorflow.{kind[4:]}"
            field.type_name = f".tensorflow.{name}.{entry.name}"
        if name == "Feature":
            field.oneof_index = 0  # oneof kind {bytes_list, float_list, int64_list}
    messages["Feature"].oneof_decl.add(name="kind")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {
        n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"tensorflow.{n}"))
        for n in messages
    }


PROTO = _build_example_classes()  # name -> message class (Example, SequenceExample, Feature, ...)

# --------------------------------------------------------------------------- TFRecord framing


def _crc_table() -> list[int]:
    table = []
    for crc in range(256):
        for _ in range(8):
            crc = (crc >> 1) ^ 0x82F63B78 if crc & 1 else crc >> 1  # reflected Castagnoli
        table.append(crc)
    return table


_CRC_TABLE = _crc_table()


def crc32c_python(data: bytes) -> int:
    """CRC-32C (Castagnoli) of `data` in pure Python (slow: ~10 MB/s)."""
    crc = 0xFFFFFFFF
    for byte in bytes(data):
        crc = _CRC_TABLE[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    import google_crc32c

    def crc32c(data: bytes) -> int:
        """CRC-32C (Castagnoli) of `data`."""
        return int(google_crc32c.value(bytes(data)))
except ImportError:  # pragma: no cover - depends on the environment
    crc32c = crc32c_python


def masked_crc(data: bytes) -> int:
    """The TFRecord mask of CRC-32C: rotate right by 15 bits, add 0xa282ead8 (mod 2^32)."""
    crc = crc32c(data)
    return (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def _open(path: Path):
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    return gzip.open(path, "rb") if gz else open(path, "rb")


def iter_tfrecords(path: str | Path, verify_crc: bool = True) -> Iterator[bytes]:
    """The payloads of a TFRecord file (plain or GZIP), in order; a short read or a CRC mismatch
    raises ReaderError naming the file and the record index."""
    path = Path(path)
    with _open(path) as f:
        index = 0
        while True:
            head = f.read(12)
            if not head:
                return
            if len(head) < 12:
                raise ReaderError(
                    path, f"truncated length header ({len(head)} of 12 bytes)", record=index
                )
            (length,), (length_crc,) = struct.unpack("<Q", head[:8]), struct.unpack("<I", head[8:])
            if verify_crc and masked_crc(head[:8]) != length_crc:
                raise ReaderError(
                    path, "length CRC mismatch (corrupt file or not a TFRecord)", record=index
                )
            body = f.read(length + 4)
            if len(body) < length + 4:
                raise ReaderError(
                    path, f"truncated record: {len(body)} of {length + 4} bytes", record=index
                )
            data, (data_crc,) = body[:length], struct.unpack("<I", body[length:])
            if verify_crc and masked_crc(data) != data_crc:
                raise ReaderError(path, "data CRC mismatch (corrupt record)", record=index)
            yield data
            index += 1


def write_tfrecords(path: str | Path, records: Iterable[bytes]) -> int:
    """Write payloads as an uncompressed TFRecord file with correct masked CRCs; return count."""
    count = 0
    with open(path, "wb") as f:
        for data in records:
            head = struct.pack("<Q", len(data))
            f.write(head + struct.pack("<I", masked_crc(head)))
            f.write(data + struct.pack("<I", masked_crc(data)))
            count += 1
    return count


def _feature(value: Any):
    feat = PROTO["Feature"]()
    arr = value if isinstance(value, list | tuple) else [value]
    if all(isinstance(v, bytes | str) for v in arr):
        feat.bytes_list.value.extend(v.encode() if isinstance(v, str) else v for v in arr)
        return feat
    arr = np.asarray(value).reshape(-1)
    if arr.dtype.kind in "biu":
        feat.int64_list.value.extend(arr.astype(np.int64).tolist())
    elif arr.dtype.kind == "f":
        feat.float_list.value.extend(arr.astype(np.float32).tolist())
    else:
        raise ValueError(f"cannot store a {arr.dtype} value in a tf.train.Feature")
    return feat


def make_example(features: Mapping[str, Any]) -> bytes:
    """Serialise a `tf.train.Example`: bytes/str (or lists of them) -> BytesList, integer and
    bool arrays -> Int64List, float arrays -> FloatList (flattened)."""
    ex = PROTO["Example"]()
    for key, value in features.items():
        ex.features.feature[key].CopyFrom(_feature(value))
    return ex.SerializeToString()


def make_sequence_example(context: Mapping[str, Any], steps: Mapping[str, Sequence[Any]]) -> bytes:
    """Serialise a `tf.train.SequenceExample`: `steps[key]` holds one value per step."""
    ex = PROTO["SequenceExample"]()
    for key, value in context.items():
        ex.context.feature[key].CopyFrom(_feature(value))
    for key, values in steps.items():
        flist = ex.feature_lists.feature_list[key]
        for value in values:
            flist.feature.add().CopyFrom(_feature(value))
    return ex.SerializeToString()


def _values(feat) -> list:
    kind = feat.WhichOneof("kind")
    return [] if kind is None else list(getattr(feat, kind).value)


def parse_record(data: bytes, record_format: str) -> dict[str, list]:
    """Flatten a serialised Example, or a SequenceExample (context keys, and per-step feature
    lists concatenated over steps, as TFDS flattens them into an Example), into key -> values.
    Raises ValueError on bytes that do not parse or on ragged per-step lists."""
    if record_format == "example":
        ex = PROTO["Example"].FromString(data)
        return {k: _values(v) for k, v in ex.features.feature.items()}
    ex = PROTO["SequenceExample"].FromString(data)
    out: dict[str, list] = {k: _values(v) for k, v in ex.context.feature.items()}
    for key, flist in ex.feature_lists.feature_list.items():
        steps = [_values(f) for f in flist.feature]
        if len({len(s) for s in steps}) > 1:
            raise ValueError(f"feature list {key!r} has steps of different lengths")
        out[key] = [v for s in steps for v in s]
    return out


# --------------------------------------------------------------------------- episodes


@dataclasses.dataclass(frozen=True)
class RldsView:
    """One camera of an RLDS dataset."""

    name: str  # view name in the episode ("primary", "wrist")
    image_key: str  # encoded images, one per step ("steps/observation/image")
    camera: CameraSpec  # fixed intrinsics and cam2world (RLDS carries no calibration)
    depth_key: str | None = None  # 16-bit PNGs or T*H*W floats per episode; None: estimated


@dataclasses.dataclass(frozen=True)
class RldsConfig:
    """Which feature keys hold what (defaults: the common Open X-Embodiment keys)."""

    views: tuple[RldsView, ...]
    action_key: str = "steps/action"  # T*A floats
    state_key: str | None = "steps/observation/state"  # T*P floats -> proprio; None: no proprio
    instruction_key: str | None = "steps/language_instruction"  # one string per step
    is_first_key: str | None = "steps/is_first"  # checked where present; None: not checked
    is_last_key: str | None = "steps/is_last"
    actions: ActionMapping = ActionMapping()  # raw actions -> 7-DoF absolute targets
    instruction: str | None = None  # used where the instruction key is None or its text empty
    depth_scale: float | None = None  # metres per stored unit; None: 1e-3 for PNG, 1 for floats
    depth_from_video: DepthFromVideo | None = None  # for views without a depth key
    frame_stride: int = 1  # keep every k-th step's images (and always the last)
    control_hz: float = 10.0  # OXE datasets mostly record 3-15 Hz; set the dataset's rate
    source: str = "rlds"  # Episode.source
    task: str = ""  # Episode.task
    success: bool = True  # demonstrations are successes unless told otherwise
    record_format: Literal["example", "sequence_example"] = "example"
    verify_crc: bool = True

    def __post_init__(self):
        if not self.views:
            raise ValueError("views: expected at least one RldsView")
        if self.record_format not in ("example", "sequence_example"):
            raise ValueError(
                f"record_format: expected 'example' or 'sequence_example', "
                f"got {self.record_format!r}"
            )
        if self.frame_stride < 1:
            raise ValueError(f"frame_stride must be >= 1, got {self.frame_stride}")
        if self.instruction_key is None and not self.instruction:
            raise ValueError("give instruction_key or instruction")


def _files(paths: str | Path | Sequence[str | Path]) -> list[Path]:
    items = [paths] if isinstance(paths, str | Path) else list(paths)
    out = []
    for p in map(Path, items):
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if ".tfrecord" in q.name)
            if not found:
                raise ReaderError(p, "directory holds no *.tfrecord* files")
            out.extend(found)
        elif not p.exists():
            raise ReaderError(p, "no such file")
        else:
            out.append(p)
    return out


def read_rlds(paths: str | Path | Sequence[str | Path], cfg: RldsConfig) -> Iterator[Episode]:
    """Episodes of TFRecord files (a file, a list, or a directory of *.tfrecord* files), one per
    record, validated. Raises ReaderError naming the file and record index on bad input."""
    for path in _files(paths):
        for index, data in enumerate(iter_tfrecords(path, cfg.verify_crc)):
            try:
                features = parse_record(data, cfg.record_format)
            except Exception as err:  # protobuf's DecodeError, ragged feature lists
                raise ReaderError(
                    path, f"not a tf.train.{_kind(cfg)}: {err}", record=index
                ) from err
            yield episode_from_features(features, cfg, path, index)


def _kind(cfg: RldsConfig) -> str:
    return "Example" if cfg.record_format == "example" else "SequenceExample"


def episode_from_features(
    features: Mapping[str, list], cfg: RldsConfig, path: str | Path, index: int
) -> Episode:
    """Map one parsed record (key -> flat values) to a validated Episode."""

    def fail(msg: str):
        raise ReaderError(path, msg, record=index)

    def get(key: str) -> list:
        if key not in features:
            near = sorted(k for k in features if k.split("/")[-1] in key)[:8]
            fail(
                f"missing feature {key!r}"
                + (f" (similar keys: {near})" if near else "")
                + f"; {len(features)} keys present"
            )
        return features[key]

    def per_step(key: str, what: str) -> np.ndarray:
        vals = np.asarray(get(key), np.float32)
        if vals.size % steps:
            fail(f"{key!r} has {vals.size} values, not a multiple of the {steps} steps ({what})")
        return vals.reshape(steps, -1)

    def sensor_depth(key: str, hw: tuple[int, int]) -> np.ndarray:
        """Depth of the kept steps: 16-bit PNGs (one per step) or T*H*W floats."""
        values = get(key)
        if values and isinstance(values[0], bytes):
            if len(values) != steps:
                fail(f"{key!r}: expected {steps} encoded depth images, got {len(values)}")
            scale = 1e-3 if cfg.depth_scale is None else cfg.depth_scale
            where = f"record {index} {key!r} step"
            out = np.stack([decode_depth_png(values[t], scale, path, f"{where} {t}") for t in keep])
        else:
            arr = np.asarray(values, np.float32)
            if arr.size != steps * hw[0] * hw[1]:
                fail(f"{key!r}: expected {steps}x{hw[0]}x{hw[1]} floats, got {arr.size}")
            arr = arr.reshape(steps, *hw)[keep]
            if (arr < 0).any():
                fail(f"{key!r}: negative depth {arr.min()}")
            out = depth_from_units(arr, 1.0 if cfg.depth_scale is None else cfg.depth_scale)
        if out.shape[1:] != tuple(hw):
            fail(
                f"{key!r}: depth is {list(out.shape[1:])}, images are {list(hw)}; register "
                "depth to the colour camera first"
            )
        return out

    first_view = cfg.views[0]
    steps = len(get(cfg.is_first_key)) if cfg.is_first_key else len(get(first_view.image_key))
    if steps < 1:
        fail("episode has no steps")
    for key, want in ((cfg.is_first_key, 0), (cfg.is_last_key, steps - 1)):
        if key:
            flags = np.asarray(get(key))
            if flags.shape != (steps,) or np.flatnonzero(flags).tolist() != [want]:
                fail(f"{key!r} must be set at step {want} only, got {flags.tolist()[:20]}")
    actions_raw = per_step(cfg.action_key, "actions")
    proprio = (
        per_step(cfg.state_key, "state") if cfg.state_key else np.zeros((steps, 0), np.float32)
    )
    if not np.isfinite(proprio).all():
        fail(f"{cfg.state_key!r} holds non-finite values")
    actions = cfg.actions.apply(actions_raw, proprio, f"{path} record {index}")

    instruction = ""
    if cfg.instruction_key:
        texts = get(cfg.instruction_key)
        if texts and not isinstance(texts[0], bytes):
            fail(f"{cfg.instruction_key!r}: expected strings, got {type(texts[0]).__name__}")
        instruction = texts[0].decode("utf-8", "replace").strip() if texts else ""
    instruction = instruction or (cfg.instruction or "")
    if not instruction:
        fail(f"empty instruction in {cfg.instruction_key!r} and no RldsConfig.instruction")

    keep = frame_indices(steps, cfg.frame_stride)
    rgb, depth, sources, scales = [], [], [], {}
    for view in cfg.views:
        images = get(view.image_key)
        if len(images) != steps or not all(isinstance(b, bytes) for b in images):
            fail(f"{view.image_key!r}: expected {steps} encoded images, got {len(images)} values")
        frames = np.stack(
            [
                decode_image(images[t], path, f"record {index} {view.image_key!r} step {t}")
                for t in keep
            ]
        )
        rgb.append(frames)
        if view.depth_key:
            depth.append(sensor_depth(view.depth_key, frames.shape[1:3]))
            sources.append("sensor")
        elif cfg.depth_from_video is not None:
            try:
                d, s = estimate_video_depth(frames, cfg.depth_from_video)
            except ValueError as err:
                fail(f"view {view.name!r}: depth estimation failed: {err}")
            depth.append(d)
            scales[view.name] = s.tolist()
            sources.append("estimated")
        else:
            fail(
                f"view {view.name!r} has no depth_key and no depth_from_video estimator: RLDS "
                "episodes without a depth sensor need RldsConfig(depth_from_video="
                "DepthFromVideo(estimator=...))"
            )
    shapes = {f.shape[1:3] for f in rgb}
    if len(shapes) > 1:
        fail(f"views have different image sizes {sorted(shapes)}; resize them before reading")
    K, c2w = fixed_cameras([v.camera for v in cfg.views], len(keep), path)
    return make_episode(
        path,
        episode_id=f"{Path(path).name}/{index:06d}",
        source=cfg.source,
        task=cfg.task,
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
        control_hz=float(cfg.control_hz),
        metadata={
            "file": Path(path).name,
            "record": index,
            "depth_source": sources,
            "depth_scales": scales,
        },
    )
