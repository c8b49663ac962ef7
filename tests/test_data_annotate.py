"""Episode schema, 3D annotation, language templates and the record format, on a synthetic box
episode (no physics, so these run in seconds)."""

import dataclasses
import re

import numpy as np
import pytest

from vla3d_jax import tokens as tk
from vla3d_jax.data import shards
from vla3d_jax.data.annotate import AnnotateConfig, annotate, keyframes
from vla3d_jax.data.schema import Episode, ObjectRef, SchemaError, find_span
from vla3d_jax.data.templates import BANK, FAMILIES, Annotator, TemplateConfig
from vla3d_jax.geometry import intrinsics_from_fovy, look_at
from vla3d_jax.synthetic import make_scene, render_boxes

H, W = 48, 64
BOXES = {
    "red": ([0.05, -0.15, 0.0], [0.15, -0.05, 0.1]),
    "blue": ([-0.2, 0.1, 0.0], [-0.1, 0.2, 0.06]),
}


def _frames(red_shift: float):
    lo = np.array([BOXES["red"][0], BOXES["blue"][0]], np.float32)
    hi = np.array([BOXES["red"][1], BOXES["blue"][1]], np.float32)
    lo[0, 0] += red_shift
    hi[0, 0] += red_shift
    scene = make_scene(lo, hi, [[0.9, 0.1, 0.1], [0.1, 0.1, 0.9]], box_ids=[2, 3])
    eyes = [(0.0, -0.9, 0.8), (0.8, 0.4, 0.7)]
    c2w = np.stack([np.asarray(look_at(e, (0.0, 0.0, 0.0))) for e in eyes]).astype(np.float32)
    K = np.broadcast_to(np.asarray(intrinsics_from_fovy(60.0, H, W)), (2, 3, 3)).astype(np.float32)
    rgb, depth, seg = (np.asarray(x) for x in render_boxes(scene, K, c2w, H, W))
    return (
        (rgb * 255).round().astype(np.uint8),
        depth.astype(np.float32),
        seg.astype(np.int32),
        K,
        c2w,
    )


def make_episode(steps: int = 40) -> Episode:
    f0, f1 = _frames(0.0), _frames(0.1)
    rgb, depth, seg, K, c2w = (np.stack([a, b]) for a, b in zip(f0, f1, strict=True))
    t = np.linspace(0, 1, steps, dtype=np.float32)[:, None]
    pos = (1 - t) * np.array([0.0, 0.0, 0.3]) + t * np.array([0.1, -0.1, 0.05])
    pos[steps // 2 :] = pos[steps // 2]  # comes to rest half way
    grip = (np.arange(steps) < steps // 2 + 3).astype(np.float32)[:, None]
    rot = np.tile([np.pi, 0.0, 0.0], (steps, 1))
    actions = np.concatenate([pos, rot, grip], axis=1).astype(np.float32)
    instruction = "push the red block to the right"
    return Episode(
        episode_id="test/push/0000001",
        source="sim/test",
        task="push_red_block_right",
        instruction=instruction,
        objects=(
            ObjectRef("the red block", 2, find_span(instruction, "the red block")),
            ObjectRef("the blue block", 3, None),
        ),
        success=True,
        views=("front", "side"),
        frame_steps=np.array([0, steps - 1], np.int32),
        rgb=rgb,
        depth=depth,
        seg=seg,
        intrinsics=np.broadcast_to(K, (2, 2, 3, 3)).copy(),
        cam2world=np.broadcast_to(c2w, (2, 2, 4, 4)).copy(),
        proprio=np.concatenate([actions, np.zeros((steps, 2), np.float32)], axis=1),
        actions=actions,
        metadata={"index": 1},
    ).validate()


@pytest.fixture(scope="module")
def episode():
    return make_episode()


@pytest.fixture(scope="module")
def annotation(episode):
    return annotate(episode, AnnotateConfig(num_points=256), seed=0)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"rgb": "float"}, "rgb"),
        ({"depth": "nan"}, "depth"),
        ({"depth": "zero"}, "depth"),
        ({"frame_steps": np.array([0, 0], np.int32)}, "frame_steps"),
        ({"frame_steps": np.array([0, 99], np.int32)}, "frame_steps"),
        ({"actions": "nan"}, "actions"),
        ({"actions": "short"}, "proprio"),
        ({"instruction": ""}, "instruction"),
        ({"cam2world": "scaled"}, "cam2world"),
        ({"objects": (ObjectRef("x", 2, (0, 99)),)}, "objects[0].span"),
    ],
)
def test_schema_rejects_bad_fields(episode, change, field):
    ((key, value),) = change.items()
    x = getattr(episode, key)
    if not isinstance(value, str):
        pass
    elif value == "float":
        value = x.astype(np.float32)
    elif value == "nan":
        value = x.copy()
        value.flat[5] = np.nan
    elif value == "zero":
        value = x.copy()
        value.flat[5] = 0.0
    elif value == "short":
        value = x[:-1]
    elif value == "scaled":
        value = x * 2
    bad = dataclasses.replace(episode, **{key: value})
    with pytest.raises(
        SchemaError, match=re.escape(f"episode 'test/push/0000001': field '{field}'")
    ):
        bad.validate()


def test_annotation_boxes_clouds_and_keyframes(episode, annotation):
    ann = annotation
    assert ann.points.shape == (2, 256, 3) and ann.points_valid.all()
    lo, hi = np.asarray(tk.BoxBounds().lo), np.asarray(tk.BoxBounds().hi)
    assert ((ann.points >= lo - 1e-6) & (ann.points <= hi + 1e-6)).all()
    # The visible AABB of the red block lies inside the true box and covers most of it.
    true = np.array(BOXES["red"][0] + BOXES["red"][1])
    box = ann.boxes[0, 0]
    assert ann.box_present[:, 0].all()
    assert (box[:3] >= true[:3] - 0.01).all() and (box[3:] <= true[3:] + 0.01).all()
    assert np.all(box[3:] - box[:3] > 0.5 * (true[3:] - true[:3]))
    assert ann.boxes[1, 0, 0] - ann.boxes[0, 0, 0] == pytest.approx(0.1, abs=0.01)  # moved 10 cm
    # Keyframes: the stop half way, the gripper opening change, the final step.
    steps = episode.num_steps
    assert list(ann.keyframes) == sorted(ann.keyframes) and ann.keyframes[-1] == steps - 1
    assert steps // 2 + 3 in ann.keyframes
    assert any(abs(k - steps // 2) <= 1 for k in ann.keyframes)
    np.testing.assert_allclose(ann.key_actions[:, 6], episode.actions[ann.keyframes, 6])


def test_keyframes_cap_keeps_the_last():
    steps = 60
    actions = np.zeros((steps, 7), np.float32)
    actions[:, 6] = np.arange(steps) % 2  # the gripper changes every step
    keys = keyframes(actions, actions, AnnotateConfig(max_keyframes=4), 30.0)
    assert list(keys) == [56, 57, 58, 59]


def test_every_family_builds_and_parses(episode, annotation):
    cfg = TemplateConfig(action_frames=1, dense_horizon=4)
    samples = Annotator(cfg).samples(episode, annotation, seed=3)
    assert {s.family for s in samples} == set(FAMILIES)
    for s in samples:
        assert s.prompt.count("<scene></scene>") == len(s.scene_frames) >= 1
        assert 0 <= s.paraphrase < len(BANK[s.family])
        if s.family == "localization":
            np.testing.assert_allclose(tk.parse_box(s.answer).unwrap(), s.target_box, atol=0.005)
        if s.family in ("key_actions", "dense_actions"):
            got = tk.parse_actions(s.answer, cfg.action_bounds).unwrap()
            np.testing.assert_allclose(got[:, :3], s.target_actions[:, :3], atol=0.005)
        if s.family in ("image_goal", "pcd_goal"):
            objs = tk.parse_objects(s.answer).unwrap()
            assert [o.noun for o in objs] == ["the red block"] and objs[0].box is not None
            assert s.goal_frame == episode.num_frames - 1
        if s.family == "verification":
            assert s.answer == ("yes" if s.scene_frames[1] == episode.num_frames - 1 else "no")
    again = Annotator(cfg).samples(episode, annotation, seed=3)
    assert [(s.prompt, s.answer) for s in again] == [(s.prompt, s.answer) for s in samples]


def test_bank_has_five_phrasings_with_the_scene_token():
    for family in FAMILIES:
        assert len(BANK[family]) >= 5, family
        assert all("{s0}" in t for t in BANK[family]), family


def test_rewriter_hook_is_used_and_guarded(episode, annotation):
    upper = Annotator(TemplateConfig(families=("task_caption",)), rewriter=lambda t, c: t.upper())
    with pytest.raises(ValueError, match="changed the interaction tokens"):
        upper.samples(episode, annotation, seed=0)
    polite = Annotator(
        TemplateConfig(families=("task_caption",)), rewriter=lambda t, c: "Please: " + t
    )
    (s,) = polite.samples(episode, annotation, seed=0)
    assert s.prompt.startswith("Please: ") and "<scene></scene>" in s.prompt


def test_record_round_trip(tmp_path, episode, annotation):
    samples = Annotator().samples(episode, annotation, seed=0)
    goal = next(s for s in samples if s.family == "pcd_goal")
    records = [shards.encode_sample(episode, annotation, s, "train") for s in (samples[0], goal)]
    families = [samples[0].family, goal.family]
    entry = shards.write_shard(tmp_path / "train-00000.array_record", records, families)
    assert entry["records"] == 2 and not list(tmp_path.glob("*.tmp"))
    index = entry["family_index"]
    assert [index["names"][i] for i in index["rows"]] == families
    with pytest.raises(ValueError, match="2 records but 1 families"):
        shards.write_shard(tmp_path / "train-00001.array_record", records, families[:1])
    back = [shards.decode_sample(r) for r in shards.read_records(tmp_path / entry["file"])]
    first, second = back
    assert first["meta"]["prompt"] == samples[0].prompt and first["goal"] is None
    frame = first["scenes"][0]
    np.testing.assert_array_equal(frame["rgb"], episode.rgb[0])
    finite = np.isfinite(episode.depth[0])
    np.testing.assert_array_equal(np.isfinite(frame["depth"]), finite)
    np.testing.assert_allclose(frame["depth"][finite], episode.depth[0][finite], atol=5e-4)
    cloud = second["goal"]["goal_cloud"]
    np.testing.assert_allclose(cloud["xyz"], annotation.points[-1], atol=1e-3)
    raw = list(shards.read_records(tmp_path / entry["file"]))
    assert [shards.decode_meta(r) for r in raw] == [d["meta"] for d in back]
    for decode in (shards.decode_sample, shards.decode_meta):
        with pytest.raises(shards.ShardError, match="file x record 3: not a vla3d-jax sample"):
            decode(b"garbage", "file x record 3")


def test_depth_beyond_uint16_millimetres_is_an_error():
    with pytest.raises(shards.ShardError, match="exceeds 65.535 m"):
        shards.depth_to_mm(np.array([[70.0]], np.float32), "frame 0")
