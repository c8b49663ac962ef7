"""Interaction tokens: exact vocabulary order, binning, round trips and strict parsing."""

import functools
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vla3d_jax import geometry, tokens
from vla3d_jax.testing import assert_lowers

SETTINGS = settings(derandomize=True, database=None, max_examples=40, deadline=None)
BOX, ACT = tokens.BoxBounds(), tokens.ActionBounds()
unit = st.floats(0.0, 1.0)


def half_bin(lo, hi):
    """Half a bin width plus float32 slack."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return (hi - lo) / (tokens.NUM_BINS - 1) / 2 + 1e-5 * (np.abs(lo) + np.abs(hi) + 1)


def split(text):
    return re.findall(r"<[^<>]+>", text)


def test_vocabulary_is_exactly_the_public_order():
    vocab = tokens.special_tokens()
    expected = (
        [f"<loc{i}>" for i in range(256)]
        + "<scene> </scene> <obj> </obj> <image> </image> <pcd> </pcd>".split()
        + [t for i in range(256) for t in (f"<aloc{i}>", f"<arot{i}>")]
        + ["<gripper0>", "<gripper1>", "<ACT_SEP>"]
    )
    assert vocab == tuple(expected)
    assert len(vocab) == len(set(vocab)) == 256 + 8 + 512 + 3 == 779
    assert all(re.fullmatch(r"</?[A-Za-z_]+\d*>", t) for t in vocab)  # catches a fused pair
    assert vocab.index(tokens.IMAGE_END) == 261 and vocab.index(tokens.PCD_START) == 262
    assert vocab[264:268] == ("<aloc0>", "<arot0>", "<aloc1>", "<arot1>")
    assert vocab[-3:] == (tokens.GRIPPER_CLOSED, tokens.GRIPPER_OPEN, tokens.ACT_SEP)
    assert tokens.special_tokens() is vocab  # cached


@SETTINGS
@given(st.floats(-10, 10), st.floats(0.01, 20), st.lists(unit, min_size=16, max_size=16))
def test_dequantize_is_within_half_a_bin(lo, width, fractions):
    hi = lo + width
    x = lo + np.array(fractions) * width
    bins, oob = tokens.quantize(x[:, None], [lo], [hi])
    assert bins.dtype == jnp.int32 and not oob.any()
    assert np.all((bins >= 0) & (bins < tokens.NUM_BINS))
    err = np.abs(np.asarray(tokens.dequantize(bins, [lo], [hi]))[:, 0] - x)
    assert np.all(err <= half_bin(lo, hi))


@SETTINGS
@given(st.lists(st.floats(1e-3, 1e6), min_size=8, max_size=8), st.booleans())
def test_out_of_bounds_values_clip_to_the_edge_bin_and_are_reported(excess, above):
    lo, hi = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 0.5, 3.0])
    edge = hi if above else lo
    x = edge + (1 if above else -1) * np.array(excess)[:, None]
    x[:, 1] = 0.25  # one in-bounds column per row
    bins, oob = tokens.quantize(x, lo, hi)
    assert np.array_equal(oob, np.tile([True, False, True], (len(excess), 1)))
    assert np.all(np.asarray(bins)[:, [0, 2]] == (255 if above else 0))
    nan_bins, nan_oob = tokens.quantize(np.array([np.nan, 0.0, 2.5]), lo, hi)
    assert nan_oob.tolist() == [True, False, False] and int(nan_bins[0]) == 0


@SETTINGS
@given(st.lists(unit, min_size=6, max_size=6), st.booleans())
def test_box_round_trip(u, spaced):
    lo, hi = np.array(BOX.lo), np.array(BOX.hi)
    a, b = lo + np.array(u[:3]) * (hi - lo), lo + np.array(u[3:]) * (hi - lo)
    box = np.concatenate([np.minimum(a, b), np.maximum(a, b)])
    encoded = tokens.encode_box(box)
    assert len(split(encoded.text)) == 6 and not encoded.any_clipped
    text = encoded.text.replace("><", "> <") if spaced else encoded.text
    decoded = tokens.parse_box(text).unwrap()
    assert decoded.shape == (6,)
    # The bins enclose the box, each corner within a bin (an axis thinner than a bin is widened
    # to one), and encode to themselves again.
    width, eps = np.tile((hi - lo) / (tokens.NUM_BINS - 1), 2), 1e-5
    assert np.all(decoded[:3] <= box[:3] + eps) and np.all(decoded[3:] >= box[3:] - eps)
    assert np.all(np.abs(decoded - box) <= width + eps) and np.all(decoded[3:] > decoded[:3])
    assert tokens.encode_box(decoded).text == encoded.text


def test_thin_boxes_keep_a_volume():
    """A box thinner than a bin, a point, or one at the workspace's top corner spans one bin per
    axis, so its IoU with itself is 1 (a flat box's would be 0)."""
    lo, hi = np.array(BOX.lo), np.array(BOX.hi)
    for box in (
        [0.1, 0.1, 0.1, 0.1, 0.1, 0.1],
        [*hi, *hi],
        [*lo, *lo],
        [0.0, 0.0, 0.5, 0.001, 0.0, 0.5],
    ):
        bins, _ = tokens.quantize_boxes(np.asarray(box, np.float32), BOX)
        assert np.all(np.asarray(bins[3:]) - np.asarray(bins[:3]) == 1), (box, bins)
        decoded = tokens.dequantize_boxes(bins, BOX)
        assert float(geometry.box_iou(decoded, decoded)) == pytest.approx(1.0)


action = st.tuples(*[unit] * 3, *[st.floats(-10, 10)] * 3, unit)


@SETTINGS
@given(st.lists(action, min_size=1, max_size=5), st.booleans(), st.booleans())
def test_action_round_trip(steps, spaced, trailing_sep):
    acts = np.array(steps, np.float64)
    acts[:, :3] = np.array(ACT.xyz_lo) + acts[:, :3] * np.subtract(ACT.xyz_hi, ACT.xyz_lo)
    encoded = tokens.encode_actions(acts)
    assert encoded.clipped.shape == acts.shape and not encoded.any_clipped  # angles wrap
    assert encoded.text.count(tokens.ACT_SEP) == len(acts) - 1
    text = encoded.text + (tokens.ACT_SEP if trailing_sep else "")
    text = text.replace("><", "> \n<") if spaced else text
    decoded = tokens.parse_actions(text).unwrap()
    assert decoded.shape == acts.shape
    tol = half_bin(ACT.lo, ACT.hi)
    assert np.all(np.abs(decoded[:, :3] - acts[:, :3]) <= tol[:3])
    angle_err = np.abs((decoded[:, 3:6] - acts[:, 3:6] + np.pi) % (2 * np.pi) - np.pi)
    assert np.all(angle_err <= tol[3:] + 1e-5)
    assert np.array_equal(decoded[:, 6], acts[:, 6] >= 0.5)


def test_action_wrapping_clipping_and_gripper_reports():
    bounds = tokens.ActionBounds(rot_lo=(-0.5, -0.5, 0.0), rot_hi=(0.5, 0.5, 2 * math.pi))
    act = [0.9, 0.0, 0.5, 2 * math.pi + 0.1, -0.6, -0.1, 1.5]
    encoded = tokens.encode_actions(act, bounds)
    assert encoded.clipped.tolist() == [[True, False, False, False, True, False, True]]
    decoded = tokens.parse_actions(encoded.text, bounds).unwrap()[0]
    np.testing.assert_allclose(decoded, [0.5, 0.0, 0.5, 0.1, -0.5, 2 * math.pi - 0.1, 1], atol=0.02)
    assert split(encoded.text)[0] == "<aloc255>" and split(encoded.text)[-1] == "<gripper1>"


def test_encode_box_reports_clipping_and_object_spans():
    encoded = tokens.encode_box([-0.7, 0.0, 0.1, 0.2, 0.9, 0.3])
    assert encoded.clipped.tolist() == [True, False, False, False, True, False]
    assert split(encoded.text)[0] == "<loc0>" and split(encoded.text)[4] == "<loc255>"
    span = tokens.encode_object(" the red cup ", [-0.1, -0.1, 0.0, 0.1, 0.1, 0.2])
    assert span.text.startswith("<obj> the red cup </obj><loc") and span.clipped.shape == (6,)
    assert tokens.encode_object("cup").text == "<obj> cup </obj>"


def test_parse_objects_in_free_text():
    cup = tokens.encode_object("the red cup", [-0.1, -0.2, 0.0, 0.1, 0.0, 0.3]).text
    text = f"<scene> pick up {cup} and put it on<obj>plate</obj> ."
    spans = tokens.parse_objects(text).unwrap()
    assert [s.noun for s in spans] == ["the red cup", "plate"]
    np.testing.assert_allclose(spans[0].box, [-0.1, -0.2, 0.0, 0.1, 0.0, 0.3], atol=2e-3)
    assert spans[1].box is None
    assert tokens.parse_objects("no objects here").unwrap() == []


LOCS = "".join(f"<loc{i}>" for i in (1, 2, 3, 9, 9, 9))
ACTION = "<aloc1><aloc2><aloc3><arot4><arot5><arot6><gripper1>"
MALFORMED = [
    (tokens.parse_box, LOCS[: LOCS.rindex("<")], "at end: expected <locN>, got end of output"),
    (tokens.parse_box, LOCS + "<loc1>", "expected end of output after six <locN>, got '<loc1>'"),
    (tokens.parse_box, LOCS.replace("<loc9>", "<loc256>", 1), "expected <locN>, got '<loc256>'"),
    (tokens.parse_box, "box: " + LOCS, "at char 0: expected <locN>, got 'box:'"),
    (tokens.parse_box, LOCS.replace("<loc1>", "<loc99>"), "box has min > max"),
    (tokens.parse_box, LOCS.replace("<loc2>", "<aloc2>"), "expected <locN>, got '<aloc2>'"),
    (tokens.parse_actions, "", "at end: expected <alocN>"),
    (tokens.parse_actions, ACTION.replace("<arot4>", "<aloc4>"), "at char 21: expected <arotN>"),
    (tokens.parse_actions, ACTION[: ACTION.rindex("<")], "at end: expected <gripper0|1>"),
    (tokens.parse_actions, ACTION.replace("<gripper1>", "<ACT_SEP>"), "expected <gripper0|1>"),
    (tokens.parse_actions, ACTION + ACTION, "expected <ACT_SEP>, got '<aloc1>'"),
    (tokens.parse_actions, ACTION + "<ACT_SEP><ACT_SEP>", "expected <alocN>, got '<ACT_SEP>'"),
    (tokens.parse_actions, ACTION + " done", "expected <ACT_SEP>, got 'done'"),
    (tokens.parse_actions, ACTION.replace("<gripper1>", "<gripper2>"), "got '<gripper2>'"),
    (tokens.parse_objects, "take <obj> the cup", "at end: expected </obj> closing the <obj> at "),
    (tokens.parse_objects, "<obj> a <obj> b </obj>", "at char 8: expected </obj> closing"),
    (tokens.parse_objects, "the cup </obj>", "at char 8: expected text or <obj>"),
    (tokens.parse_objects, "the cup " + LOCS, "got '<loc1>'"),
    (tokens.parse_objects, "<obj> cup </obj>" + LOCS[:-6] + " ok", "expected <locN>, got 'ok'"),
    (tokens.parse_objects, "<obj>cup</obj>" + LOCS + "<loc3>", "at char 50: expected text or"),
    (tokens.parse_objects, "<obj> </obj>", "at char 0: expected a noun"),
]


@pytest.mark.parametrize(("parse", "text", "message"), MALFORMED)
def test_malformed_output_fails_with_a_reason(parse, text, message):
    result = parse(text)
    assert not result.ok and result.value is None
    assert message in result.error, result.error
    with pytest.raises(tokens.TokenParseError, match=re.escape(result.error)):
        result.unwrap()
    assert issubclass(tokens.TokenParseError, ValueError)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: tokens.BoxBounds(lo=(0, 0, 0), hi=(0, 1, 1)), "lo must be < hi in every"),
        (lambda: tokens.BoxBounds(lo=(0, 0)), "lo must be 3 finite floats"),
        (lambda: tokens.BoxBounds(hi=0.5), "hi must be 3 finite floats, got 0.5"),
        (lambda: tokens.ActionBounds(xyz_hi=(1, math.inf, 1)), "xyz_hi must be 3 finite"),
        (lambda: tokens.ActionBounds(rot_lo=(-4, -1, -1)), "rot_hi - rot_lo must be at most"),
        (lambda: tokens.quantize([1.0], [1.0], [0.0]), "lo must be < hi"),
        (lambda: tokens.quantize([1.0], [np.nan], [2.0]), "lo must be a finite"),
        (lambda: tokens.quantize(np.ones((2, 4)), [0.0] * 3, [1.0] * 3), "shape [..., 3]"),
        (lambda: tokens.quantize([1.0], 0.0, 1.0, num_bins=1), "num_bins must be an int >= 2"),
        (lambda: tokens.encode_box([0.0] * 5), "box must have shape [6]"),
        (lambda: tokens.encode_box([0.1, 0, 0, 0, 0.1, 0.1]), "min <= max"),
        (lambda: tokens.encode_box([np.nan] * 6), "box must be finite"),
        (lambda: tokens.encode_actions(np.zeros((2, 6))), "actions must have shape [T, 7]"),
        (lambda: tokens.encode_actions(np.zeros((0, 7))), "with T >= 1"),
        (lambda: tokens.encode_object("a <loc1>"), "object noun must be non-empty text"),
    ],
)
def test_bad_configuration_and_input_raise_clear_errors(make, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make()


def test_bounds_are_normalised_to_hashable_float_tuples():
    bounds = tokens.BoxBounds(lo=[-1, -1, 0], hi=[1, 1, 2])
    assert bounds.lo == (-1.0, -1.0, 0.0) and bounds.hi == (1.0, 1.0, 2.0)
    assert hash(bounds) == hash(tokens.BoxBounds((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0)))
    assert ACT.lo == ACT.xyz_lo + ACT.rot_lo and len(ACT.hi) == 6


def test_quantize_jits_once_and_matches_numpy():
    traces = []

    def f(x):
        traces.append(None)
        return tokens.quantize(x, BOX.lo, BOX.hi)

    jitted = jax.jit(f)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.uniform(-0.8, 1.2, (4, 50, 3)).astype(np.float32)
        bins, oob = jitted(x)
        lo, hi = np.array(BOX.lo), np.array(BOX.hi)
        expected = np.round((np.clip(x, lo, hi) - lo) / (hi - lo) * 255)
        assert np.array_equal(bins, expected) and np.array_equal(oob, (x < lo) | (x > hi))
        assert bins.shape == oob.shape == (4, 50, 3)
    assert len(traces) == 1
    assert_lowers(functools.partial(tokens.quantize_actions, bounds=ACT), jnp.zeros((2, 8, 7)))


VOCAB = {t: 1000 + i for i, t in enumerate(tokens.special_tokens())}


def test_token_ids_and_id_sequences_back_to_values():
    ids = tokens.token_ids(VOCAB)
    assert ids.loc[7] == 1007 and ids.aloc[0] == 1264 and ids.arot[255] == 1775
    assert ids.gripper.tolist() == [1776, 1777] and ids.act_sep == 1778
    assert ids.loc.shape == ids.aloc.shape == ids.arot.shape == (256,)
    acts = tokens.encode_actions(np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0]] * 2)).text
    seq = np.array([VOCAB[t] for t in split(acts)])
    np.testing.assert_array_equal(
        tokens.ids_to_actions(seq, ids).unwrap(), tokens.parse_actions(acts).unwrap()
    )
    box = np.array([VOCAB[t] for t in split(LOCS)])
    expected = tokens.parse_box(LOCS).unwrap()
    np.testing.assert_array_equal(tokens.ids_to_box(box, ids).unwrap(), expected)
    bad = tokens.ids_to_box(np.concatenate([box[:3], [5], box[4:]]), ids)
    assert bad.error == "at token 3: expected <locN>, got 'id 5'"
    twice = tokens.ids_to_actions(np.concatenate([seq[:7], seq[:7]]), ids)
    assert twice.error.startswith("at token 7: expected <ACT_SEP>, got '<aloc")


def test_token_ids_rejects_incomplete_tokenizers():
    missing = {t: i for t, i in VOCAB.items() if t != "<arot3>"}
    with pytest.raises(ValueError, match="no id for '<arot3>'"):
        tokens.token_ids(missing)
    with pytest.raises(ValueError, match="no id for '<loc0>'"):
        tokens.token_ids(lambda piece: 0 if piece == "<loc0>" else VOCAB[piece], unk_id=0)
    with pytest.raises(ValueError, match="maps '<loc0>' and '<loc1>' to the id 3"):
        tokens.token_ids({t: 3 if t in ("<loc0>", "<loc1>") else i for t, i in VOCAB.items()})
