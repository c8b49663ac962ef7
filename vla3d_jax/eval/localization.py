"""Localization metrics: 3D IoU, Acc@25 and Acc@50 of boxes decoded from model text.

A prediction is read as a bare box (six `<loc>` tokens) or, failing that, as the first
`<obj> noun </obj>` span that carries a box. A prediction that parses to no box scores IoU 0 and
is counted in `num_parse_failures` with its error; it is never dropped from the denominator.
Acc@k counts IoU >= k (the ScanRefer convention; a tie at exactly k counts as a hit).
"""

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from vla3d_jax.geometry import box_iou
from vla3d_jax.tokens import DEFAULT_BOX_BOUNDS, BoxBounds, Parsed, parse_box, parse_objects

THRESHOLDS = (0.25, 0.5)


def box_from_text(text: str, bounds: BoxBounds = DEFAULT_BOX_BOUNDS) -> Parsed[np.ndarray]:
    """Decoded text -> Parsed box [6]: a bare box, else the first object span's box."""
    bare = parse_box(text, bounds)
    if bare.ok:
        return bare
    objects = parse_objects(text, bounds)
    if objects.ok:
        for span in objects.value:
            if span.box is not None:
                return Parsed(span.box)
        return Parsed(None, "no box: neither six <locN> nor an <obj> span followed by six <locN>")
    return Parsed(None, f"as a bare box: {bare.error}; as object spans: {objects.error}")


@jax.jit
def iou_accuracy(pred: ArrayLike, target: ArrayLike, valid: ArrayLike) -> dict[str, jax.Array]:
    """pred, target: [N, 6] boxes; valid: [N] bool (False where the prediction did not parse).

    Returns iou [N] (0 where not valid), mean_iou, acc_25 and acc_50 as fractions in [0, 1] over
    all N samples.
    """
    pred, target, valid = jnp.asarray(pred, jnp.float32), jnp.asarray(target), jnp.asarray(valid)
    if pred.ndim != 2 or pred.shape[-1] != 6 or target.shape != pred.shape:
        raise ValueError(f"pred and target must both be [N, 6], got {pred.shape}, {target.shape}")
    if valid.shape != pred.shape[:1] or valid.dtype != jnp.bool_:
        raise ValueError(f"valid must be bool [{pred.shape[0]}], got {valid.dtype} {valid.shape}")
    iou = jnp.where(valid, box_iou(jnp.where(valid[:, None], pred, 0.0), target), 0.0)
    out = {"iou": iou, "mean_iou": jnp.mean(iou)}
    for k in THRESHOLDS:
        out[f"acc_{round(k * 100)}"] = jnp.mean(iou >= k)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class LocalizationScores:
    """Mean IoU, Acc@25 and Acc@50 on 0-100 (the paper's table) over every sample."""

    iou: float
    acc_25: float
    acc_50: float
    num_samples: int
    num_parse_failures: int
    per_sample_iou: np.ndarray  # [N] float32, 0 for a parse failure
    parse_errors: tuple[tuple[int, str], ...]  # (sample index, why it did not parse)


def localization_scores(
    predictions: Sequence[str], target_boxes: ArrayLike, bounds: BoxBounds = DEFAULT_BOX_BOUNDS
) -> LocalizationScores:
    """predictions: N decoded texts; target_boxes: [N, 6] true AABBs (min xyz, max xyz), metres."""
    if isinstance(predictions, str):
        raise TypeError("predictions must be a sequence of decoded texts, not one str")
    target = np.asarray(target_boxes, np.float32)
    if target.ndim != 2 or target.shape[1] != 6 or len(target) != len(predictions):
        raise ValueError(
            f"target_boxes must be [N, 6] with N = {len(predictions)} predictions, "
            f"got {target.shape}"
        )
    if not len(target):
        raise ValueError("need at least one sample, got no predictions")
    bad = np.flatnonzero(~np.isfinite(target).all(1) | np.any(target[:, :3] > target[:, 3:], 1))
    if len(bad):
        raise ValueError(
            f"target_boxes[{bad[0]}] must be finite with min <= max, got {target[bad[0]]} "
            f"({len(bad)} such rows); drop samples whose object is not visible"
        )
    parsed = [box_from_text(t, bounds) for t in predictions]
    pred = np.stack([p.value if p.ok else np.zeros(6, np.float32) for p in parsed])
    valid = np.array([p.ok for p in parsed])
    out = jax.device_get(iou_accuracy(pred, target, valid))
    errors = tuple((i, p.error) for i, p in enumerate(parsed) if not p.ok)
    return LocalizationScores(
        iou=100.0 * float(out["mean_iou"]),
        acc_25=100.0 * float(out["acc_25"]),
        acc_50=100.0 * float(out["acc_50"]),
        num_samples=len(predictions),
        num_parse_failures=len(errors),
        per_sample_iou=np.asarray(out["iou"]),
        parse_errors=errors,
    )
