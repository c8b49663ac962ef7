"""Action metrics: token accuracy of predicted action ids and errors of decoded 7-DoF actions.

Token accuracy compares predicted and target ids position by position (teacher-forced argmax or
decoded ids padded to the target length), ignoring target padding. It is reported over every
target token, over action tokens only (`<aloc>`, `<arot>`, `<gripper>`), and per 7-DoF field
(x, y, z, roll, pitch, yaw, gripper): a field is an action token's position since the last
`<ACT_SEP>` of the target.

Action errors decode predictions (text or ids) with the interaction-token grammar and compare
them with the true continuous actions: absolute error per field, position in metres, rotation in
radians with the difference wrapped into [-pi, pi), and the gripper. A prediction that does not
parse is counted in `num_parse_failures` (with its error) and contributes no steps; one with a
different number of actions than its target is counted in `num_length_mismatch` and compared over
the steps both have.
"""

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.typing import ArrayLike

from vla3d_jax.tokens import (
    DEFAULT_ACTION_BOUNDS,
    ActionBounds,
    Parsed,
    TokenIds,
    ids_to_actions,
    parse_actions,
)

FIELDS = ("x", "y", "z", "roll", "pitch", "yaw", "gripper")


@functools.partial(jax.jit, static_argnames="pad_id")
def action_token_counts(
    pred: ArrayLike, target: ArrayLike, action_ids: ArrayLike, act_sep_id: ArrayLike, pad_id: int
) -> dict[str, jax.Array]:
    """Correct / total counts (int32) of predicted ids, to sum over batches.

    pred, target: [B, L] token ids; target positions equal to `pad_id` or negative (the -100
    ignore convention) are skipped. action_ids: [K] ids of every `<aloc>`, `<arot>` and
    `<gripper>` token; act_sep_id: the `<ACT_SEP>` id. Returns token_* and action_* scalars and
    field_* [7].
    """
    pred, target = jnp.asarray(pred), jnp.asarray(target)
    if pred.ndim != 2 or pred.shape != target.shape:
        raise ValueError(f"pred and target must both be [B, L], got {pred.shape}, {target.shape}")
    valid = (target != pad_id) & (target >= 0)
    correct = (pred == target) & valid
    is_field = jnp.isin(target, jnp.asarray(action_ids)) & valid
    is_sep = (target == act_sep_id) & valid
    seen = jnp.cumsum(is_field, axis=1)  # action tokens up to and including each position
    # seen is non-decreasing, so its running max at separators is its value at the last one.
    before_action = lax.cummax(jnp.where(is_sep, seen, 0), axis=1)
    field = jnp.where(is_field, seen - before_action - 1, -1)  # 0..6 inside an action
    onehot = field[..., None] == jnp.arange(len(FIELDS))  # [B, L, 7]
    count = functools.partial(jnp.sum, dtype=jnp.int32)
    return {
        "token_correct": count(correct),
        "token_total": count(valid),
        "action_correct": count(correct & is_field),
        "action_total": count(is_field),
        "field_correct": count(onehot & correct[..., None], axis=(0, 1)),
        "field_total": count(onehot, axis=(0, 1)),
    }


def _action_id_array(vocab: TokenIds) -> np.ndarray:
    return np.concatenate([vocab.aloc, vocab.arot, vocab.gripper]).astype(np.int32)


def action_token_accuracy(
    pred: ArrayLike, target: ArrayLike, vocab: TokenIds, pad_id: int = 0
) -> dict[str, float]:
    """Accuracy on 0-100: "token", "action" and one per field ("x" .. "gripper").

    pred, target: [B, L] ids (see `action_token_counts`). Raises ValueError when the targets
    hold no action token, where an accuracy would mean nothing.
    """
    counts = jax.device_get(
        action_token_counts(pred, target, _action_id_array(vocab), vocab.act_sep, pad_id=pad_id)
    )
    if counts["action_total"] == 0:
        raise ValueError("target holds no action tokens (<aloc>/<arot>/<gripper>) outside padding")
    out = {
        "token": 100.0 * counts["token_correct"] / counts["token_total"],
        "action": 100.0 * counts["action_correct"] / counts["action_total"],
    }
    for k, name in enumerate(FIELDS):
        total = counts["field_total"][k]
        out[name] = 100.0 * counts["field_correct"][k] / total if total else float("nan")
    return out


@jax.jit
def action_abs_errors(pred: ArrayLike, target: ArrayLike, mask: ArrayLike) -> dict[str, jax.Array]:
    """Summed absolute errors of 7-DoF actions over valid steps, to sum over batches.

    pred, target: [B, T, 7] (xyz metres, roll / pitch / yaw radians, gripper); mask: [B, T] bool.
    Rotation differences are wrapped into [-pi, pi). Returns abs_sum [7], position_l2_sum (summed
    Euclidean position error) and steps (number of valid steps).
    """
    pred, target = jnp.asarray(pred, jnp.float32), jnp.asarray(target, jnp.float32)
    mask = jnp.asarray(mask, bool)
    if pred.ndim != 3 or pred.shape[-1] != 7 or pred.shape != target.shape:
        raise ValueError(
            f"pred and target must both be [B, T, 7], got {pred.shape}, {target.shape}"
        )
    if mask.shape != pred.shape[:2]:
        raise ValueError(f"mask must be [B, T] = {pred.shape[:2]}, got {mask.shape}")
    diff = pred - target
    rot = jnp.mod(diff[..., 3:6] + jnp.pi, 2 * jnp.pi) - jnp.pi
    diff = jnp.concatenate([diff[..., :3], rot, diff[..., 6:]], -1)
    weight = mask[..., None].astype(jnp.float32)
    return {
        "abs_sum": jnp.sum(jnp.abs(diff) * weight, axis=(0, 1)),
        "position_l2_sum": jnp.sum(jnp.linalg.norm(diff[..., :3], axis=-1) * mask),
        "steps": jnp.sum(mask, dtype=jnp.int32),
    }


@dataclasses.dataclass(frozen=True, eq=False)
class ActionErrors:
    """Mean absolute errors over compared steps, and what could not be compared."""

    mae: dict[str, float]  # per field: x, y, z (m), roll, pitch, yaw (rad), gripper
    position_mae: float  # mean over x, y, z, metres
    position_l2: float  # mean Euclidean position error, metres
    rotation_mae: float  # mean over the three angles, radians
    gripper_mae: float
    num_samples: int
    num_parse_failures: int
    num_length_mismatch: int
    num_steps_compared: int
    parse_errors: tuple[tuple[int, str], ...]  # (sample index, why it did not parse)


def _decode(
    prediction: str | ArrayLike,
    vocab: TokenIds | None,
    bounds: ActionBounds,
    stop_ids: Sequence[int],
) -> Parsed[np.ndarray]:
    if isinstance(prediction, str):
        return parse_actions(prediction, bounds)
    if vocab is None:
        raise ValueError("predictions given as ids need `vocab` (tokens.token_ids(tokenizer))")
    ids = np.asarray(prediction).reshape(-1)
    stops = np.flatnonzero(np.isin(ids, np.asarray(stop_ids, ids.dtype)))
    return ids_to_actions(ids[: stops[0]] if len(stops) else ids, vocab, bounds)


def action_errors(
    predictions: Sequence[str] | Sequence[ArrayLike],
    targets: Sequence[ArrayLike],
    vocab: TokenIds | None = None,
    bounds: ActionBounds = DEFAULT_ACTION_BOUNDS,
    stop_ids: Sequence[int] = (0, 1),
) -> ActionErrors:
    """Decode each prediction and compare it with its true actions.

    predictions: N decoded texts, or N id sequences [L] (cut at the first of `stop_ids`: our
    tokenizer's pad 0 and eos 1), which need `vocab`. targets: N arrays [T_i, 7] (or [7]).
    """
    if isinstance(predictions, str) or len(predictions) != len(targets) or not len(targets):
        raise ValueError(
            f"predictions and targets must be non-empty sequences of one entry per sample, got "
            f"{type(predictions).__name__} of {len(predictions)} and {len(targets)} targets"
        )
    truth = []
    for i, t in enumerate(targets):
        t = np.asarray(t, np.float32)
        t = t[None] if t.ndim == 1 else t
        if t.ndim != 2 or t.shape[1] != 7 or not len(t) or not np.isfinite(t).all():
            raise ValueError(f"targets[{i}] must be finite [T, 7] or [7] actions, got {t.shape}")
        truth.append(t)
    parsed = [_decode(p, vocab, bounds, stop_ids) for p in predictions]
    errors = tuple((i, p.error) for i, p in enumerate(parsed) if not p.ok)
    horizon = max(len(t) for t in truth)
    pred = np.zeros((len(truth), horizon, 7), np.float32)
    true = np.zeros_like(pred)
    mask = np.zeros(pred.shape[:2], bool)
    mismatch = 0
    for i, (p, t) in enumerate(zip(parsed, truth, strict=True)):
        if not p.ok:
            continue
        mismatch += len(p.value) != len(t)
        n = min(len(p.value), len(t))
        pred[i, :n], true[i, :n], mask[i, :n] = p.value[:n], t[:n], True
    sums = jax.device_get(action_abs_errors(pred, true, mask))
    steps = int(sums["steps"])
    mae = sums["abs_sum"] / steps if steps else np.full(7, np.nan)
    return ActionErrors(
        mae=dict(zip(FIELDS, map(float, mae), strict=True)),
        position_mae=float(np.mean(mae[:3])),
        position_l2=float(sums["position_l2_sum"] / steps) if steps else float("nan"),
        rotation_mae=float(np.mean(mae[3:6])),
        gripper_mae=float(mae[6]),
        num_samples=len(truth),
        num_parse_failures=len(errors),
        num_length_mismatch=mismatch,
        num_steps_compared=steps,
        parse_errors=errors,
    )
