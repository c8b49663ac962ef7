"""Localization (IoU, Acc@25/50 from decoded text) and action metrics (token accuracy, MAE)."""

import math
import re

import numpy as np
import pytest

from vla3d_jax import tokens
from vla3d_jax.eval import actions, localization
from vla3d_jax.testing import assert_lowers

BOX = tokens.BoxBounds()  # 1 m on every axis, so IoU in bin units equals IoU in metres
VOCAB = {t: 1000 + i for i, t in enumerate(tokens.special_tokens())}
IDS = tokens.token_ids(VOCAB)
PAD, EOS, TEXT = 0, 1, 500


def locs(*bins):
    return "".join(tokens.loc_token(b) for b in bins)


def box_of(*bins):
    return np.asarray(tokens.dequantize_boxes(np.array(bins), BOX))


def to_ids(text):
    return [VOCAB[t] for t in re.findall(r"<[^<>]+>", text)]


# --------------------------------------------------------------------------------- localization


def test_localization_scores_with_parse_failures_counted():
    truth = np.stack([box_of(0, 0, 0, 10, 10, 10)] * 5)
    preds = [
        locs(0, 0, 0, 10, 10, 10),  # IoU 1
        locs(5, 0, 0, 15, 10, 10),  # 500 / 1500 = 1/3
        "<obj> the red cup </obj>" + locs(0, 0, 0, 10, 10, 18),  # 1000 / 1800
        "the cup is on the left",  # no box: IoU 0, counted
        locs(9, 0, 0, 1, 10, 10),  # min > max: a parse failure
    ]
    out = localization.localization_scores(preds, truth, BOX)
    expected = np.array([1.0, 1 / 3, 1000 / 1800, 0.0, 0.0])
    np.testing.assert_allclose(out.per_sample_iou, expected, atol=1e-4)
    assert out.iou == pytest.approx(100 * expected.mean(), abs=1e-2)
    assert out.acc_25 == pytest.approx(60.0) and out.acc_50 == pytest.approx(40.0)
    assert out.num_samples == 5 and out.num_parse_failures == 2
    assert [i for i, _ in out.parse_errors] == [3, 4]
    assert "min > max" in out.parse_errors[1][1]


def test_box_from_text_prefers_a_bare_box_then_the_first_object_box():
    bare = localization.box_from_text(locs(1, 2, 3, 4, 5, 6), BOX)
    np.testing.assert_allclose(bare.unwrap(), box_of(1, 2, 3, 4, 5, 6))
    two = "<obj> bowl </obj> and <obj> cup </obj>" + locs(1, 1, 1, 2, 2, 2)
    np.testing.assert_allclose(
        localization.box_from_text(two, BOX).unwrap(), box_of(1, 1, 1, 2, 2, 2)
    )
    assert "no box" in localization.box_from_text("<obj> cup </obj>", BOX).error


def test_localization_rejects_bad_targets():
    with pytest.raises(ValueError, match=r"target_boxes must be \[N, 6\] with N = 2"):
        localization.localization_scores(["a", "b"], np.zeros((3, 6)))
    empty = np.array([[np.inf] * 3 + [-np.inf] * 3])
    with pytest.raises(ValueError, match=r"target_boxes\[0\] must be finite"):
        localization.localization_scores(["a"], empty)


def test_iou_accuracy_lowers():
    box = np.zeros((4, 6), np.float32)
    assert_lowers(localization.iou_accuracy, box, box, np.ones(4, bool))


# --------------------------------------------------------------------------------- token accuracy

ACT_A = tokens.encode_actions([[0.1, 0.2, 0.3, 0.1, 0.2, 0.3, 1.0], [0.0, 0.0, 0.5, 0, 0, 0, 0]])
ACT_B = tokens.encode_actions([0.2, -0.2, 0.4, 1.0, -1.0, 0.5, 1.0])


def token_batch():
    row_a = [TEXT, *to_ids(ACT_A.text), EOS, PAD, PAD]  # 1 + 15 + 1 valid, then padding
    row_b = [*to_ids(ACT_B.text), EOS] + [-100] * 11  # -100 is ignored like padding
    target = np.array([row_a, row_b], np.int32)
    pred = target.copy()
    pred[0, 2] = IDS.aloc[7] if target[0, 2] != IDS.aloc[7] else IDS.aloc[8]  # action 1, field y
    pred[0, 1 + 8 + 6] = IDS.gripper[1 - (target[0, 15] == IDS.gripper[1])]  # action 2, gripper
    pred[0, -2:] = 7  # padding positions are not scored
    pred[1, 8:] = 3
    return pred, target


def test_action_token_accuracy_per_token_and_field():
    pred, target = token_batch()
    acc = actions.action_token_accuracy(pred, target, IDS, pad_id=PAD)
    assert acc["token"] == pytest.approx(100 * 23 / 25)
    assert acc["action"] == pytest.approx(100 * 19 / 21)
    for name in actions.FIELDS:
        expected = 2 / 3 if name in ("y", "gripper") else 1.0
        assert acc[name] == pytest.approx(100 * expected), name
    counts = actions.action_token_counts(
        pred, target, np.concatenate([IDS.aloc, IDS.arot, IDS.gripper]), IDS.act_sep, pad_id=PAD
    )
    assert counts["field_total"].tolist() == [3] * 7


def test_action_token_accuracy_needs_action_targets():
    target = np.array([[TEXT, TEXT, EOS, PAD]])
    with pytest.raises(ValueError, match="no action tokens"):
        actions.action_token_accuracy(target, target, IDS)


def test_action_token_counts_lowers():
    ids = np.zeros((2, 16), np.int32)
    assert_lowers(actions.action_token_counts, ids, ids, IDS.aloc, IDS.act_sep, pad_id=0)


# --------------------------------------------------------------------------------- action errors


def wrapped_abs(a, b):
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    d[..., 3:6] = (d[..., 3:6] + math.pi) % (2 * math.pi) - math.pi
    return np.abs(d)


def test_action_errors_match_decoded_values_and_count_failures():
    truth = [
        np.array([[0.1, 0.2, 0.3, 0.1, 0.2, 3.1, 1.0], [0.0, 0.1, 0.5, 0.0, 0.0, 0.0, 0.0]]),
        np.array([0.2, -0.2, 0.4, 1.0, -1.0, 0.5, 1.0]),
        np.array([0.0] * 7),
    ]
    first = np.array(truth[0])
    first[0, 5] = -3.1  # across the +-pi seam: the error is 2*pi - 6.2, not 6.2
    first[1, 0] += 0.1
    preds = [
        tokens.encode_actions(first).text,
        tokens.encode_actions(np.stack([truth[1]] * 2)).text,  # one action too many
        "<aloc3> nonsense",
    ]
    out = actions.action_errors(preds, truth)
    decoded = [tokens.parse_actions(p).unwrap() for p in preds[:2]]
    errors = np.concatenate(
        [wrapped_abs(decoded[0], truth[0]), wrapped_abs(decoded[1][:1], truth[1][None])]
    )
    np.testing.assert_allclose([out.mae[f] for f in actions.FIELDS], errors.mean(0), atol=1e-5)
    assert out.mae["yaw"] < 0.1  # the wrapped yaw error stays small
    assert out.position_mae == pytest.approx(errors[:, :3].mean(), abs=1e-5)
    l2 = np.linalg.norm(
        np.concatenate([decoded[0], decoded[1][:1]])[:, :3]
        - np.concatenate([truth[0], truth[1][None]])[:, :3],
        axis=1,
    )
    assert out.position_l2 == pytest.approx(l2.mean(), abs=1e-5)
    assert out.num_steps_compared == 3 and out.num_length_mismatch == 1
    assert out.num_parse_failures == 1 and out.parse_errors[0][0] == 2


def test_action_errors_from_ids_equal_those_from_text():
    truth = [np.array([0.1, 0.2, 0.3, 0.1, 0.2, 0.3, 1.0])]
    text = tokens.encode_actions(truth[0] + 0.05).text
    from_text = actions.action_errors([text], truth)
    from_ids = actions.action_errors([np.array([*to_ids(text), EOS, PAD, PAD])], truth, IDS)
    assert from_ids.mae == from_text.mae and from_ids.num_parse_failures == 0
    with pytest.raises(ValueError, match="need `vocab`"):
        actions.action_errors([np.array(to_ids(text))], truth)
    with pytest.raises(ValueError, match=r"targets\[0\] must be finite"):
        actions.action_errors([text], [np.full(7, np.nan)])


def test_action_abs_errors_wraps_rotation_and_masks_steps():
    pred = np.zeros((1, 2, 7), np.float32)
    target = np.zeros((1, 2, 7), np.float32)
    pred[0, 0, 5], target[0, 0, 5] = -3.1, 3.1
    pred[0, 1] = 5.0  # masked out
    out = actions.action_abs_errors(pred, target, np.array([[True, False]]))
    np.testing.assert_allclose(out["abs_sum"][5], 2 * math.pi - 6.2, atol=1e-5)
    assert float(out["abs_sum"].sum()) == pytest.approx(2 * math.pi - 6.2, abs=1e-5)
    assert int(out["steps"]) == 1
    assert_lowers(actions.action_abs_errors, pred, target, np.ones((1, 2), bool))
