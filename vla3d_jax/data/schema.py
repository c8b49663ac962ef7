"""The episode schema every source is turned into (MJX rollouts and real recordings alike), with
validation that names the episode, the field and what was expected.

An episode has T control steps (dense actions and proprioception, one per step) and F <= T
frames (multi-view RGB-D, segmentation where the source has it, and cameras), taken at the steps
`frame_steps`. The last frame shows the final state: the goal of goal generation.

Conventions: depth is metric z-depth in metres with `inf` where a ray returned nothing (never 0
or NaN); cameras follow `vla3d_jax.geometry` (OpenCV axes, `cam2world` [4, 4]); actions are
7-DoF absolute end-effector targets (xyz in metres, extrinsic XYZ Euler angles in radians,
gripper opening in [0, 1]); segmentation ids are the source's object ids (0 = background).
"""

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

ACTION_SIZE = 7
SCHEMA_VERSION = 1


class SchemaError(ValueError):
    """An episode (or a field of one) that does not follow the schema."""


@dataclasses.dataclass(frozen=True)
class ObjectRef:
    """An object of the episode: its name as language uses it ("the red block"), its id in the
    segmentation images (-1 where the source has no segmentation), and where the instruction
    mentions it (character span [start, end) into `Episode.instruction`, or None)."""

    name: str
    segment_id: int = -1
    span: tuple[int, int] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "segment_id": self.segment_id, "span": self.span}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> "ObjectRef":
        span = d.get("span")
        return cls(str(d["name"]), int(d.get("segment_id", -1)), tuple(span) if span else None)


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """One demonstration. Array fields are numpy; `validate()` checks all of them."""

    episode_id: str  # unique within its source, e.g. "calvin/open_drawer/000042"
    source: str  # "sim/playtable", "sim/rlbench", or the real dataset's name
    task: str  # task name ("open_drawer"); free text for real data without task labels
    instruction: str  # the language instruction
    objects: tuple[ObjectRef, ...]  # objects of interest (targets first)
    success: bool  # whether the episode achieved its task
    views: tuple[str, ...]  # camera names, in the order of the V axis
    frame_steps: np.ndarray  # int32 [F] strictly increasing control-step index of each frame
    rgb: np.ndarray  # uint8 [F, V, H, W, 3]
    depth: np.ndarray  # float32 [F, V, H, W] metres, inf = no return
    intrinsics: np.ndarray  # float32 [F, V, 3, 3]
    cam2world: np.ndarray  # float32 [F, V, 4, 4]
    proprio: np.ndarray  # float32 [T, P] (P may be 0)
    actions: np.ndarray  # float32 [T, 7]
    seg: np.ndarray | None = None  # int32 [F, V, H, W] object ids, 0 = background; None: none
    control_hz: float = 30.0  # control steps per second
    metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # JSON-able extras

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.frame_steps.shape[0])

    def validate(self) -> "Episode":
        """Raise SchemaError naming the first problem; return self when the episode is valid."""
        validate_episode(self)
        return self


def _fail(ep: Any, field: str, message: str) -> None:
    name = getattr(ep, "episode_id", "?")
    raise SchemaError(f"episode {name!r}: field {field!r}: {message}")


def _check_array(ep, field: str, dtype, shape: tuple) -> np.ndarray:
    x = getattr(ep, field)
    if not isinstance(x, np.ndarray):
        _fail(ep, field, f"expected a numpy array, got {type(x).__name__}")
    if x.dtype != np.dtype(dtype):
        _fail(ep, field, f"expected dtype {np.dtype(dtype)}, got {x.dtype}")
    want = " ".join("?" if s is None else str(s) for s in shape)
    if x.ndim != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, x.shape, strict=False)
    ):
        _fail(ep, field, f"expected shape [{want}], got {list(x.shape)}")
    return x


def validate_episode(ep: Episode) -> None:
    """Check every field of `ep` (see `Episode`); raise SchemaError on the first problem."""
    for field in ("episode_id", "source", "task", "instruction"):
        value = getattr(ep, field, None)
        if not isinstance(value, str) or (field != "task" and not value.strip()):
            _fail(ep, field, f"expected a non-empty string, got {value!r}")
    if not isinstance(ep.success, bool | np.bool_):
        _fail(ep, "success", f"expected a bool, got {type(ep.success).__name__}")
    if not ep.views or not all(isinstance(v, str) and v for v in ep.views):
        _fail(ep, "views", f"expected a non-empty tuple of camera names, got {ep.views!r}")
    if not (isinstance(ep.control_hz, int | float) and ep.control_hz > 0):
        _fail(ep, "control_hz", f"expected a positive number, got {ep.control_hz!r}")

    actions = _check_array(ep, "actions", np.float32, (None, ACTION_SIZE))
    steps = actions.shape[0]
    if steps < 1:
        _fail(ep, "actions", "expected at least one step")
    if not np.isfinite(actions).all():
        bad = np.argwhere(~np.isfinite(actions))[0]
        _fail(ep, "actions", f"non-finite value at step {bad[0]}, dimension {bad[1]}")
    grip = actions[:, 6]
    if (grip < 0).any() or (grip > 1).any():
        span = f"[{grip.min()}, {grip.max()}]"
        _fail(ep, "actions", f"gripper (dimension 6) must lie in [0, 1], got values in {span}")
    proprio = _check_array(ep, "proprio", np.float32, (steps, None))
    if not np.isfinite(proprio).all():
        _fail(ep, "proprio", f"non-finite value at step {np.argwhere(~np.isfinite(proprio))[0][0]}")

    frame_steps = _check_array(ep, "frame_steps", np.int32, (None,))
    frames = frame_steps.shape[0]
    if frames < 1:
        _fail(ep, "frame_steps", "expected at least one frame")
    if (np.diff(frame_steps) <= 0).any() or frame_steps[0] < 0 or frame_steps[-1] >= steps:
        _fail(
            ep,
            "frame_steps",
            f"expected strictly increasing step indices in [0, {steps}), "
            f"got {frame_steps.tolist()}",
        )
    views = len(ep.views)
    rgb = _check_array(ep, "rgb", np.uint8, (frames, views, None, None, 3))
    h, w = rgb.shape[2:4]
    if h < 1 or w < 1:
        _fail(ep, "rgb", f"expected non-empty images, got {h}x{w}")
    depth = _check_array(ep, "depth", np.float32, (frames, views, h, w))
    if np.isnan(depth).any():
        _fail(ep, "depth", "NaN depth (use inf for pixels without a return)")
    if (depth <= 0).any():
        _fail(ep, "depth", f"depth must be > 0 metres or inf, got minimum {depth.min()}")
    if ep.seg is not None:
        seg = _check_array(ep, "seg", np.int32, (frames, views, h, w))
        if (seg < 0).any():
            _fail(ep, "seg", f"segment ids must be >= 0 (0 = background), got {seg.min()}")
    K = _check_array(ep, "intrinsics", np.float32, (frames, views, 3, 3))
    if not np.isfinite(K).all() or (K[..., 0, 0] <= 0).any() or (K[..., 1, 1] <= 0).any():
        _fail(ep, "intrinsics", "expected finite matrices with positive focal lengths")
    c2w = _check_array(ep, "cam2world", np.float32, (frames, views, 4, 4))
    if not np.isfinite(c2w).all():
        _fail(ep, "cam2world", "non-finite value")
    if not np.allclose(c2w[..., 3, :], [0, 0, 0, 1], atol=1e-5):
        _fail(ep, "cam2world", "expected rigid transforms with last row [0, 0, 0, 1]")
    rot = c2w[..., :3, :3]
    eye = np.einsum("...ji,...jk->...ik", rot, rot)
    if not np.allclose(eye, np.eye(3), atol=1e-3):
        _fail(ep, "cam2world", "rotation part is not orthonormal")

    names = set()
    for i, obj in enumerate(ep.objects):
        if not isinstance(obj, ObjectRef) or not obj.name.strip():
            _fail(ep, f"objects[{i}]", f"expected an ObjectRef with a name, got {obj!r}")
        if obj.name in names:
            _fail(ep, f"objects[{i}]", f"duplicate object name {obj.name!r}")
        names.add(obj.name)
        if obj.span is not None:
            a, b = obj.span
            if not 0 <= a < b <= len(ep.instruction):
                _fail(ep, f"objects[{i}].span", f"{obj.span} outside the instruction")
        if obj.segment_id >= 0 and ep.seg is None:
            _fail(ep, f"objects[{i}].segment_id", "given, but the episode has no segmentation")


def find_span(text: str, phrase: str) -> tuple[int, int] | None:
    """Character span of the first case-insensitive occurrence of `phrase` in `text`."""
    i = text.lower().find(phrase.lower())
    return None if i < 0 else (i, i + len(phrase))
