"""The interaction-token vocabulary: the one place that knows the special tokens and their order,
how boxes and 7-DoF actions are quantised into them, and how model output is parsed back.

Text formats written here (the parsers also accept any whitespace between tokens, since decoded
SentencePiece text may or may not carry spaces around special tokens):

- box:     `<loc12><loc40><loc0><loc90><loc77><loc31>` (x_min, y_min, z_min, x_max, y_max, z_max)
- object:  `<obj> the red cup </obj>`, optionally followed directly by its box
- actions: `<aloc..>x3 <arot..>x3 <gripper0|1>` per action, joined by `<ACT_SEP>`. No trailing
  `<ACT_SEP>` is written (it separates, as in the paper); the parser accepts one.
"""

import dataclasses
import functools
import math
import re
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

NUM_BINS = 256
SCENE_START, SCENE_END = "<scene>", "</scene>"
OBJ_START, OBJ_END = "<obj>", "</obj>"
IMAGE_START, IMAGE_END = "<image>", "</image>"
PCD_START, PCD_END = "<pcd>", "</pcd>"
GRIPPER_CLOSED, GRIPPER_OPEN = "<gripper0>", "<gripper1>"
ACT_SEP = "<ACT_SEP>"


def loc_token(b: int) -> str:
    return f"<loc{b}>"


def aloc_token(b: int) -> str:
    return f"<aloc{b}>"


def arot_token(b: int) -> str:
    return f"<arot{b}>"


@functools.cache
def special_tokens() -> tuple[str, ...]:
    """All 779 interaction tokens in the order they are appended to the vocabulary.

    The order fixes their ids, so it must match the public checkpoints exactly (whose list lost a
    comma and fused `</image><pcd>` into one token; we keep them apart, a test checks every one).
    """
    bins = range(NUM_BINS)
    named = (SCENE_START, SCENE_END, OBJ_START, OBJ_END, IMAGE_START, IMAGE_END, PCD_START, PCD_END)
    actions = tuple(t for b in bins for t in (aloc_token(b), arot_token(b)))
    return (*map(loc_token, bins), *named, *actions, GRIPPER_CLOSED, GRIPPER_OPEN, ACT_SEP)


# token -> (kind, bin); kind is "loc" / "aloc" / "arot" / "gripper", or the token itself.
_KIND = {t: (t, -1) for t in special_tokens()}
_KIND.update({f"<{k}{b}>": (k, b) for k in ("loc", "aloc", "arot") for b in range(NUM_BINS)})
_KIND.update({GRIPPER_CLOSED: ("gripper", 0), GRIPPER_OPEN: ("gripper", 1)})
_EXPECTED = {"loc": "<locN>", "aloc": "<alocN>", "arot": "<arotN>", "gripper": "<gripper0|1>"}


def _check_bounds(cfg: object, prefix: str) -> None:
    """Validate `{prefix}lo` / `{prefix}hi` of a frozen config; store them as float 3-tuples."""
    for field in (f"{prefix}lo", f"{prefix}hi"):
        value = getattr(cfg, field)
        try:
            value = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            value = None
        if value is None or len(value) != 3 or not all(map(math.isfinite, value)):
            raise ValueError(f"{field} must be 3 finite floats, got {getattr(cfg, field)!r}")
        object.__setattr__(cfg, field, value)  # lists / ints from the CLI become float tuples
    lo, hi = getattr(cfg, f"{prefix}lo"), getattr(cfg, f"{prefix}hi")
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise ValueError(f"{prefix}lo must be < {prefix}hi in every dimension, got {lo}, {hi}")


@dataclasses.dataclass(frozen=True)
class BoxBounds:
    """Workspace that `<loc>` bins cover, metres in the world frame. 256 bins over 1 m is ~4 mm."""

    lo: tuple[float, float, float] = (-0.5, -0.5, 0.0)  # x, y centred on the table; z from its top
    hi: tuple[float, float, float] = (0.5, 0.5, 1.0)

    def __post_init__(self):
        _check_bounds(self, "")


@dataclasses.dataclass(frozen=True)
class ActionBounds:
    """Per-dimension range of the 7-DoF action bins (the gripper is a binary token, not binned)."""

    xyz_lo: tuple[float, float, float] = (-0.5, -0.5, 0.0)  # end-effector position, metres
    xyz_hi: tuple[float, float, float] = (0.5, 0.5, 1.0)
    # Euler angles, radians. Angles are wrapped into the 2*pi window centred on the range before
    # clipping, so a full-circle range never clips; a range wider than 2*pi would waste bins.
    rot_lo: tuple[float, float, float] = (-math.pi, -math.pi, -math.pi)
    rot_hi: tuple[float, float, float] = (math.pi, math.pi, math.pi)

    def __post_init__(self):
        _check_bounds(self, "xyz_")
        _check_bounds(self, "rot_")
        lo, hi = self.rot_lo, self.rot_hi
        if any(b - a > 2 * math.pi + 1e-9 for a, b in zip(lo, hi, strict=True)):
            raise ValueError(f"rot_hi - rot_lo must be at most 2*pi, got {lo}, {hi}")

    @property
    def lo(self) -> tuple[float, ...]:
        return self.xyz_lo + self.rot_lo

    @property
    def hi(self) -> tuple[float, ...]:
        return self.xyz_hi + self.rot_hi


# Module-level defaults, so that signatures do not call a constructor.
DEFAULT_BOX_BOUNDS = BoxBounds()
DEFAULT_ACTION_BOUNDS = ActionBounds()


def _bounds_arrays(
    values: jax.Array, lo: ArrayLike, hi: ArrayLike, num_bins: int
) -> tuple[np.ndarray, np.ndarray]:
    """Bounds are static configuration, so they are checked eagerly with numpy even under jit."""
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    for name, v in (("lo", lo), ("hi", hi)):
        if v.ndim > 1 or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be a finite scalar or [D] vector, got {v}")
    if lo.shape != hi.shape or not np.all(lo < hi):
        raise ValueError(f"lo must be < hi with the same shape, got lo={lo} and hi={hi}")
    if not isinstance(num_bins, int) or num_bins < 2:
        raise ValueError(f"num_bins must be an int >= 2, got {num_bins!r}")
    if lo.ndim and (values.ndim == 0 or values.shape[-1] != lo.shape[0]):
        raise ValueError(f"values must have shape [..., {lo.shape[0]}], got {values.shape}")
    return lo, hi


# Bounds configs are hashable, hence static: eager callers (the encoders and parsers) pay one
# dispatch per call instead of one per op; under an outer jit these are inlined.
_jit_over_bounds = functools.partial(jax.jit, static_argnames="bounds")


def quantize(
    values: ArrayLike, lo: ArrayLike, hi: ArrayLike, num_bins: int = NUM_BINS
) -> tuple[jax.Array, jax.Array]:
    """RT-1 binning: clip to [lo, hi], then `round((v - lo) / (hi - lo) * (num_bins - 1))`.

    values: [..., D]; lo, hi: [D] or scalars (static). Returns bins [..., D] int32 and
    out_of_bounds [..., D] bool, true where a value was clipped or is NaN (NaN gets bin 0).
    """
    scaled, out_of_bounds = _scaled(values, lo, hi, num_bins)
    return jnp.round(scaled).astype(jnp.int32), out_of_bounds


def _scaled(values: ArrayLike, lo: ArrayLike, hi: ArrayLike, num_bins: int):
    """Values clipped to [lo, hi] in bin units, [0, num_bins - 1], and where they were clipped."""
    values = jnp.asarray(values, jnp.float32)
    lo, hi = _bounds_arrays(values, lo, hi, num_bins)
    nan = jnp.isnan(values)
    out_of_bounds = nan | (values < lo) | (values > hi)
    unit = (jnp.clip(jnp.where(nan, lo, values), lo, hi) - lo) / (hi - lo)
    return unit * (num_bins - 1), out_of_bounds


def dequantize(
    bins: ArrayLike, lo: ArrayLike, hi: ArrayLike, num_bins: int = NUM_BINS
) -> jax.Array:
    """Bin values `lo + bins / (num_bins - 1) * (hi - lo)`: bins [..., D] ints -> [..., D] f32."""
    bins = jnp.asarray(bins)
    lo, hi = _bounds_arrays(bins, lo, hi, num_bins)
    return lo + bins.astype(jnp.float32) / (num_bins - 1) * (hi - lo)


# Slack, in bins, under which a corner counts as on a bin edge: decoded boxes encode to the same
# bins again despite float rounding.
_EDGE_SLACK = 1e-3


@_jit_over_bounds
def quantize_boxes(boxes: ArrayLike, bounds: BoxBounds) -> tuple[jax.Array, jax.Array]:
    """boxes: [..., 6] (min xyz, max xyz) -> bins [..., 6] int32, out_of_bounds [..., 6] bool.

    The bins enclose the (clipped) box: the min corner rounds down, the max corner up, and
    each axis spans at least one bin, so a box thinner than a bin (a small LED seen as a few
    points, a face seen edge-on) keeps a volume for IoU. Clipping is reported as `quantize` does.
    """
    x, out_of_bounds = _scaled(boxes, bounds.lo * 2, bounds.hi * 2, NUM_BINS)
    low = jnp.floor(x[..., :3] + _EDGE_SLACK).astype(jnp.int32)
    high = jnp.ceil(x[..., 3:] - _EDGE_SLACK).astype(jnp.int32)
    flat = high <= low
    high = jnp.where(flat, jnp.minimum(low + 1, NUM_BINS - 1), high)
    low = jnp.where(flat, high - 1, low)
    return jnp.concatenate([low, high], axis=-1), out_of_bounds


@_jit_over_bounds
def dequantize_boxes(bins: ArrayLike, bounds: BoxBounds) -> jax.Array:
    """bins: [..., 6] -> boxes [..., 6] float32."""
    return dequantize(bins, bounds.lo * 2, bounds.hi * 2)


def wrap_angles(angles: ArrayLike, lo: ArrayLike, hi: ArrayLike) -> jax.Array:
    """Wrap angles into the 2*pi window centred on [lo, hi] (the representative nearest it)."""
    mid = (jnp.asarray(lo, jnp.float32) + jnp.asarray(hi, jnp.float32)) / 2
    return mid + jnp.mod(jnp.asarray(angles, jnp.float32) - mid + jnp.pi, 2 * jnp.pi) - jnp.pi


@_jit_over_bounds
def quantize_actions(actions: ArrayLike, bounds: ActionBounds) -> tuple[jax.Array, jax.Array]:
    """actions: [..., 7] (xyz, 3 angles, gripper) -> bins [..., 7] int32, out_of_bounds [..., 7].

    Rotations are wrapped before clipping. The gripper bin is `gripper >= 0.5`; a gripper value
    outside [0, 1] (or NaN) is reported as out of bounds.
    """
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim == 0 or actions.shape[-1] != 7:
        raise ValueError(f"actions must have shape [..., 7], got {actions.shape}")
    rot = wrap_angles(actions[..., 3:6], bounds.rot_lo, bounds.rot_hi)
    bins, oob = quantize(jnp.concatenate([actions[..., :3], rot], -1), bounds.lo, bounds.hi)
    grip = actions[..., 6:]
    grip_oob = jnp.isnan(grip) | (grip < 0) | (grip > 1)
    grip_bin = (grip >= 0.5).astype(jnp.int32)
    return jnp.concatenate([bins, grip_bin], -1), jnp.concatenate([oob, grip_oob], -1)


@_jit_over_bounds
def dequantize_actions(bins: ArrayLike, bounds: ActionBounds) -> jax.Array:
    """bins: [..., 7] -> actions [..., 7] float32 (gripper 0.0 or 1.0)."""
    bins = jnp.asarray(bins)
    values = dequantize(bins[..., :6], bounds.lo, bounds.hi)
    return jnp.concatenate([values, bins[..., 6:].astype(jnp.float32)], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class Encoded:
    """Token text and which input values were clipped (same shape as the input)."""

    text: str
    clipped: np.ndarray  # bool

    @property
    def any_clipped(self) -> bool:
        return bool(self.clipped.any())


def _finite(name: str, values: np.ndarray, ok_shape: bool, shape: str) -> np.ndarray:
    if not ok_shape:
        raise ValueError(f"{name} must have shape {shape}, got {values.shape}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name} must be finite, got {values}")
    return values


def encode_box(box: ArrayLike, bounds: BoxBounds = DEFAULT_BOX_BOUNDS) -> Encoded:
    """box: [6] (x_min, y_min, z_min, x_max, y_max, z_max) -> six `<loc>` tokens."""
    box = np.asarray(box, np.float32)
    box = _finite("box", box, box.shape == (6,), "[6]")
    if np.any(box[:3] > box[3:]):
        raise ValueError(f"box must have min <= max on every axis, got {box}")
    bins, oob = quantize_boxes(box, bounds)
    return Encoded("".join(map(loc_token, np.asarray(bins))), np.asarray(oob))


def encode_object(
    noun: str, box: ArrayLike | None = None, bounds: BoxBounds = DEFAULT_BOX_BOUNDS
) -> Encoded:
    """`<obj> noun </obj>`, followed by the box's `<loc>` tokens when a [6] box is given."""
    if not noun.strip() or "<" in noun or ">" in noun:
        raise ValueError(f"object noun must be non-empty text without '<' or '>', got {noun!r}")
    span = f"{OBJ_START} {noun.strip()} {OBJ_END}"
    if box is None:
        return Encoded(span, np.zeros(0, bool))
    encoded = encode_box(box, bounds)
    return Encoded(span + encoded.text, encoded.clipped)


def encode_actions(actions: ArrayLike, bounds: ActionBounds = DEFAULT_ACTION_BOUNDS) -> Encoded:
    """actions: [T, 7] or [7] -> `<aloc>x3 <arot>x3 <gripperK>` per action, joined by ACT_SEP."""
    actions = np.asarray(actions, np.float32)
    actions = actions[None] if actions.ndim == 1 else actions
    shape_ok = actions.ndim == 2 and actions.shape[1] == 7 and len(actions) > 0
    actions = _finite("actions", actions, shape_ok, "[T, 7] or [7] with T >= 1")
    bins, oob = map(np.asarray, quantize_actions(actions, bounds))
    steps = [
        "".join(map(aloc_token, b[:3])) + "".join(map(arot_token, b[3:6])) + f"<gripper{b[6]}>"
        for b in bins
    ]
    return Encoded(ACT_SEP.join(steps), oob)


class TokenParseError(ValueError):
    """Model output that does not follow the interaction-token grammar."""


@dataclasses.dataclass(frozen=True, eq=False)
class Parsed[T]:
    """A parse result: `value` when `ok`, else `error` saying where and what was expected."""

    value: T | None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    def unwrap(self) -> T:
        if self.error is not None:
            raise TokenParseError(self.error)
        return self.value


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSpan:
    """One `<obj> noun </obj>` span of parsed text."""

    noun: str
    box: np.ndarray | None  # [6] float32, or None when the span carries no box


# A special-token-like piece, a run of plain text, or a stray angle bracket; whitespace separates.
_PIECE_RE = re.compile(r"<[^<>\s]*>|[^<>\s]+|[<>]")


class _Cursor:
    """Walks (start, end, piece) triples; `unit` names positions in errors ("char" or "token")."""

    def __init__(self, pieces: list[tuple[int, int, str]], unit: str):
        self.pieces, self.unit, self.i = pieces, unit, 0

    def kind(self) -> str | None:
        """Kind of the current piece (see _KIND); "text" for anything else, None at the end."""
        return _KIND.get(self.pieces[self.i][2], ("text", -1))[0] if self.i < len(self) else None

    def __len__(self) -> int:
        return len(self.pieces)

    def fail(self, expected: str) -> TokenParseError:
        if self.i >= len(self):
            return TokenParseError(f"at end: expected {expected}, got end of output")
        start, _, piece = self.pieces[self.i]
        return TokenParseError(f"at {self.unit} {start}: expected {expected}, got {piece!r}")

    def take(self, kind: str) -> int:
        if self.kind() != kind:
            raise self.fail(_EXPECTED.get(kind, kind))
        self.i += 1
        return _KIND[self.pieces[self.i - 1][2]][1]


def _take_box(cur: _Cursor, bounds: BoxBounds) -> np.ndarray:
    start = cur.i
    bins = np.array([cur.take("loc") for _ in range(6)])
    if np.any(bins[:3] > bins[3:]):
        where = cur.pieces[start][0]
        raise TokenParseError(f"at {cur.unit} {where}: box has min > max, bins {bins.tolist()}")
    return np.asarray(dequantize_boxes(bins, bounds))


def _box(cur: _Cursor, bounds: BoxBounds) -> np.ndarray:
    box = _take_box(cur, bounds)
    if cur.kind() is not None:
        raise cur.fail("end of output after six <locN>")
    return box


def _actions(cur: _Cursor, bounds: ActionBounds) -> np.ndarray:
    bins = []
    while True:
        bins.append([cur.take(k) for k in ("aloc",) * 3 + ("arot",) * 3 + ("gripper",)])
        if cur.kind() is None:
            break
        cur.take(ACT_SEP)
        if cur.kind() is None:  # a trailing separator
            break
    return np.asarray(dequantize_actions(np.array(bins), bounds))


def _objects(cur: _Cursor, text: str, bounds: BoxBounds) -> list[ObjectSpan]:
    spans = []
    while cur.kind() is not None:
        if cur.kind() in ("loc", OBJ_END):
            raise cur.fail(f"text or {OBJ_START} (a box follows only an object span)")
        if cur.kind() != OBJ_START:
            cur.i += 1  # free text and other special tokens between spans
            continue
        start, opened, _ = cur.pieces[cur.i]
        cur.i += 1
        while cur.kind() == "text":
            cur.i += 1
        if cur.kind() != OBJ_END:
            raise cur.fail(f"{OBJ_END} closing the {OBJ_START} at char {start}")
        noun = text[opened : cur.pieces[cur.i][0]].strip()
        cur.i += 1
        if not noun:
            raise TokenParseError(f"at char {start}: expected a noun inside {OBJ_START} {OBJ_END}")
        spans.append(ObjectSpan(noun, _take_box(cur, bounds) if cur.kind() == "loc" else None))
    return spans


def _text_cursor(text: str) -> _Cursor:
    return _Cursor([(m.start(), m.end(), m.group()) for m in _PIECE_RE.finditer(text)], "char")


def _run[T](parse: Callable[[], T]) -> Parsed[T]:
    try:
        return Parsed(parse())
    except TokenParseError as err:
        return Parsed(None, str(err))


def parse_box(text: str, bounds: BoxBounds = DEFAULT_BOX_BOUNDS) -> Parsed[np.ndarray]:
    """Exactly six `<loc>` tokens -> box [6] float32."""
    return _run(lambda: _box(_text_cursor(text), bounds))


def parse_actions(text: str, bounds: ActionBounds = DEFAULT_ACTION_BOUNDS) -> Parsed[np.ndarray]:
    """One or more actions joined by `<ACT_SEP>` (a trailing one is allowed) -> [T, 7] float32."""
    return _run(lambda: _actions(_text_cursor(text), bounds))


def parse_objects(text: str, bounds: BoxBounds = DEFAULT_BOX_BOUNDS) -> Parsed[list[ObjectSpan]]:
    """Every `<obj> noun </obj>` span in free text, each with its box if six `<loc>` follow."""
    return _run(lambda: _objects(_text_cursor(text), text, bounds))


@dataclasses.dataclass(frozen=True, eq=False)
class TokenIds:
    """Ids of the interaction tokens in one tokenizer (for constrained decoding and id -> value)."""

    loc: np.ndarray  # [NUM_BINS] int32: loc[b] is the id of <loc{b}>
    aloc: np.ndarray  # [NUM_BINS] int32
    arot: np.ndarray  # [NUM_BINS] int32
    gripper: np.ndarray  # [2] int32: ids of <gripper0>, <gripper1>
    act_sep: int
    token_of: Mapping[int, str]  # id -> special token, for every special token


def token_ids(
    piece_to_id: Mapping[str, int] | Callable[[str], int], unk_id: int | None = None
) -> TokenIds:
    """Look every special token up in a tokenizer (a dict, or e.g. SentencePiece's `piece_to_id`).

    Raises ValueError naming the token when one is missing, maps to `unk_id`, or shares an id.
    """
    lookup = piece_to_id.get if isinstance(piece_to_id, Mapping) else piece_to_id
    token_of = {}
    for token in special_tokens():
        i = lookup(token)
        if i is None or i == unk_id:
            raise ValueError(f"tokenizer has no id for {token!r}; extend it with special_tokens()")
        if int(i) in token_of:
            raise ValueError(f"tokenizer maps {token_of[int(i)]!r} and {token!r} to the id {i}")
        token_of[int(i)] = token
    ids = np.array(list(token_of), np.int32)  # in special_tokens() order
    return TokenIds(
        loc=ids[:NUM_BINS],
        aloc=ids[NUM_BINS + 8 : -3 : 2],
        arot=ids[NUM_BINS + 9 : -3 : 2],
        gripper=ids[-3:-1],
        act_sep=int(ids[-1]),
        token_of=token_of,
    )


def _id_cursor(ids: ArrayLike, vocab: TokenIds) -> _Cursor:
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise ValueError(f"ids must have shape [L], got {ids.shape}")
    pieces = [vocab.token_of.get(int(i), f"id {int(i)}") for i in ids]
    return _Cursor([(k, k + 1, p) for k, p in enumerate(pieces)], "token")


def ids_to_box(
    ids: ArrayLike, vocab: TokenIds, bounds: BoxBounds = DEFAULT_BOX_BOUNDS
) -> Parsed[np.ndarray]:
    """ids: [6] token ids -> Parsed box [6] float32 (trim EOS / padding first)."""
    return _run(lambda: _box(_id_cursor(ids, vocab), bounds))


def ids_to_actions(
    ids: ArrayLike, vocab: TokenIds, bounds: ActionBounds = DEFAULT_ACTION_BOUNDS
) -> Parsed[np.ndarray]:
    """ids: [L] token ids -> Parsed actions [T, 7] float32 (trim EOS / padding first)."""
    return _run(lambda: _actions(_id_cursor(ids, vocab), bounds))
