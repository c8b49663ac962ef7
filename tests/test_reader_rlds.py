"""RLDS / OXE TFRecord reader: write episodes with our own TFRecord writer (Example and
SequenceExample), read them back, and check that corrupt or incomplete input names the file and
the record index."""

import gzip
import json
import struct

import cv2
import numpy as np
import pytest

from vla3d_jax.data.depth_align import DepthFromVideo
from vla3d_jax.data.readers.common import ActionMapping, CameraSpec, ReaderError
from vla3d_jax.data.readers.rlds import (
    RldsConfig,
    RldsView,
    crc32c,
    crc32c_python,
    iter_tfrecords,
    make_example,
    make_sequence_example,
    masked_crc,
    read_rlds,
    write_tfrecords,
)

T, H, W = 5, 24, 32
K = [[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]
CAM = CameraSpec(cam2world=np.eye(4), intrinsics=K)


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def _episode(rng, instruction="pick up the red block"):
    rgb = rng.integers(0, 255, (T, H, W, 3), dtype=np.uint8)
    depth_mm = rng.integers(300, 2000, (T, H, W)).astype(np.uint16)
    depth_mm[:, 0, 0] = 0  # no return
    actions = rng.uniform(-0.5, 0.5, (T, 7)).astype(np.float32)
    actions[:, 6] = rng.uniform(0, 1, T)
    state = rng.normal(size=(T, 8)).astype(np.float32)
    features = {
        # PNG stores BGR: encode the BGR version so that the decoded RGB equals `rgb`.
        "steps/observation/image": [_png(f[..., ::-1]) for f in rgb],
        "steps/observation/depth": [_png(d) for d in depth_mm],
        "steps/action": actions,
        "steps/observation/state": state,
        "steps/language_instruction": [instruction] * T,
        "steps/is_first": np.eye(T, dtype=bool)[0],
        "steps/is_last": np.eye(T, dtype=bool)[-1],
        "steps/reward": np.eye(T, dtype=np.float32)[-1],
    }
    return features, dict(rgb=rgb, depth_mm=depth_mm, actions=actions, state=state)


def _cfg(**kw):
    view = RldsView("primary", "steps/observation/image", CAM, depth_key="steps/observation/depth")
    kw.setdefault("actions", ActionMapping(raw_is_ee_absolute=True))
    return RldsConfig(views=(view,), **kw)


def test_crc32c_known_value_and_mask():
    assert crc32c(b"123456789") == 0xE3069283 == crc32c_python(b"123456789")
    data = bytes(range(256)) * 3
    assert crc32c(data) == crc32c_python(data)
    assert masked_crc(b"") == ((0 >> 15 | 0 << 17) + 0xA282EAD8) & 0xFFFFFFFF


def test_roundtrip_examples(tmp_path):
    rng = np.random.default_rng(0)
    eps = [_episode(rng, f"task {i}") for i in range(3)]
    path = tmp_path / "ds-train.tfrecord-00000-of-00001"
    assert write_tfrecords(path, [make_example(f) for f, _ in eps]) == 3
    assert len(list(iter_tfrecords(path))) == 3
    out = list(read_rlds(tmp_path, _cfg(frame_stride=2, control_hz=5.0)))
    assert [e.episode_id for e in out] == [f"{path.name}/{i:06d}" for i in range(3)]
    for ep, (_, truth) in zip(out, eps, strict=True):
        np.testing.assert_array_equal(ep.frame_steps, [0, 2, 4])
        np.testing.assert_array_equal(ep.rgb[:, 0], truth["rgb"][[0, 2, 4]])
        want = truth["depth_mm"][[0, 2, 4]].astype(np.float32) / 1000
        want[want == 0] = np.inf
        np.testing.assert_allclose(ep.depth[:, 0], want, rtol=1e-6)
        np.testing.assert_array_equal(ep.actions, truth["actions"])
        np.testing.assert_array_equal(ep.proprio, truth["state"])
        assert ep.control_hz == 5.0 and ep.views == ("primary",)
        np.testing.assert_allclose(ep.intrinsics[0, 0], K)
    assert out[1].instruction == "task 1"
    json.dumps(out[1].metadata)  # JSON-able, as the schema asks


def test_sequence_example_and_gzip(tmp_path):
    rng = np.random.default_rng(1)
    features, truth = _episode(rng)
    steps = {k: list(v) for k, v in features.items() if k.startswith("steps/")}
    steps["steps/action"] = [a for a in truth["actions"]]
    rec = make_sequence_example({"episode_metadata/file_path": "x"}, steps)
    plain = tmp_path / "plain.tfrecord"
    write_tfrecords(plain, [rec])
    gz = tmp_path / "comp.tfrecord.gz"
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    for path in (plain, gz):
        (ep,) = read_rlds(path, _cfg(record_format="sequence_example"))
        np.testing.assert_array_equal(ep.actions, truth["actions"])
        np.testing.assert_array_equal(ep.rgb[:, 0], truth["rgb"])


def test_estimated_depth_and_action_mapping(tmp_path):
    rng = np.random.default_rng(2)
    features, truth = _episode(rng)
    features["steps/action"] = np.concatenate(
        [truth["actions"][:, :6], 2 * truth["actions"][:, 6:] - 1], axis=1
    )  # gripper in [-1, 1], as many OXE datasets store it
    path = tmp_path / "a.tfrecord"
    write_tfrecords(path, [make_example(features)])
    view = RldsView("primary", "steps/observation/image", CAM)
    static = np.full((H, W), 2.0, np.float32)
    cfg = RldsConfig(
        views=(view,),
        actions=ActionMapping(fn=lambda a, p: np.concatenate([a[:, :6], (a[:, 6:] + 1) / 2], 1)),
        depth_from_video=DepthFromVideo(lambda rgb: static, metric_scale=0.5),
    )
    # Random frames have no static background: alignment must refuse, naming the record.
    with pytest.raises(ReaderError, match=r"a\.tfrecord, record 0: view 'primary': depth estim"):
        list(read_rlds(path, cfg))
    still = np.repeat(truth["rgb"][:1], T, axis=0)
    features["steps/observation/image"] = [_png(f[..., ::-1]) for f in still]
    write_tfrecords(path, [make_example(features)])
    (ep,) = read_rlds(path, cfg)
    np.testing.assert_allclose(ep.actions, truth["actions"], atol=1e-6)
    np.testing.assert_allclose(ep.depth, 1.0)
    assert ep.metadata["depth_source"] == ["estimated"]
    np.testing.assert_allclose(ep.metadata["depth_scales"]["primary"], 1.0)


def test_corrupt_crc_names_file_and_record(tmp_path):
    rng = np.random.default_rng(3)
    path = tmp_path / "bad.tfrecord"
    write_tfrecords(path, [make_example(_episode(rng)[0]) for _ in range(2)])
    blob = bytearray(path.read_bytes())
    (first_len,) = struct.unpack("<Q", blob[:8])
    second = 12 + first_len + 4
    blob[second + 12 + 100] ^= 0xFF  # flip a payload byte of record 1
    path.write_bytes(bytes(blob))
    with pytest.raises(ReaderError, match=r"bad\.tfrecord, record 1: data CRC mismatch"):
        list(read_rlds(path, _cfg()))
    blob[second + 12 + 100] ^= 0xFF  # restore it
    path.write_bytes(bytes(blob[: second + 40]))
    with pytest.raises(ReaderError, match=r"record 1: truncated record"):
        list(iter_tfrecords(path))
    blob[4] ^= 0x01  # corrupt record 0's length field
    path.write_bytes(bytes(blob))
    with pytest.raises(ReaderError, match=r"bad\.tfrecord, record 0: length CRC"):
        list(iter_tfrecords(path))
    path.write_bytes(bytes(blob[: second + 40]))
    with pytest.raises(ReaderError, match=r"record 0: truncated record"):
        list(iter_tfrecords(path, verify_crc=False))  # the bad length now reads past the end


def test_missing_key_and_bad_content_name_the_record(tmp_path):
    rng = np.random.default_rng(4)
    good, _ = _episode(rng)
    no_action = {k: v for k, v in good.items() if k != "steps/action"}
    path = tmp_path / "m.tfrecord"
    write_tfrecords(path, [make_example(good), make_example(no_action)])
    with pytest.raises(ReaderError, match=r"m\.tfrecord, record 1: missing feature 'steps/action'"):
        list(read_rlds(path, _cfg()))
    # Without a mapping, a 7-dim action is not assumed to be an absolute end-effector target.
    with pytest.raises(ReaderError, match="no mapping was given"):
        next(read_rlds(path, _cfg(actions=ActionMapping())))
    bad_first = dict(good, **{"steps/is_first": np.eye(T, dtype=bool)[1]})
    bad_img = dict(good, **{"steps/observation/image": [b"not an image"] * T})
    ragged = dict(good, **{"steps/action": np.zeros(T * 7 - 1, np.float32)})
    for feats, msg in [
        (bad_first, "must be set at step 0 only"),
        (bad_img, "cannot decode 12 bytes"),
        (ragged, "not a multiple of the 5 steps"),
    ]:
        write_tfrecords(path, [make_example(feats)])
        with pytest.raises(ReaderError, match=msg):
            list(read_rlds(path, _cfg()))
    # No depth key and no estimator: a clear error, not zeros.
    view = RldsView("primary", "steps/observation/image", CAM)
    write_tfrecords(path, [make_example(good)])
    cfg = RldsConfig(views=(view,), actions=ActionMapping(raw_is_ee_absolute=True))
    with pytest.raises(ReaderError, match="no depth_key and no depth_from_video"):
        list(read_rlds(path, cfg))
    path.write_bytes(b"")
    assert list(read_rlds(path, _cfg())) == []
    write_tfrecords(path, [b"\xff\xff\xff"])
    with pytest.raises(ReaderError, match=r"record 0: not a tf.train.Example"):
        list(read_rlds(path, _cfg()))


def test_float_depth_and_bad_depth(tmp_path):
    rng = np.random.default_rng(5)
    features, truth = _episode(rng)
    metres = rng.uniform(0.3, 2.0, (T, H, W)).astype(np.float32)
    metres[:, 2, 3] = 0.0  # no return
    path = tmp_path / "f.tfrecord"
    write_tfrecords(path, [make_example(dict(features, **{"steps/observation/depth": metres}))])
    (ep,) = read_rlds(path, _cfg())
    np.testing.assert_array_equal(ep.depth[:, 0, 5:], metres[:, 5:])
    assert np.isinf(ep.depth[:, 0, 2, 3]).all()
    for bad, msg in [(metres[:, :10], "expected 5x24x32 floats"), (-metres, "negative depth")]:
        write_tfrecords(path, [make_example(dict(features, **{"steps/observation/depth": bad}))])
        with pytest.raises(
            ReaderError,
            match=rf"f\.tfrecord, record 0: 'steps/observation/depth'"
            rf": {msg}",
        ):
            list(read_rlds(path, _cfg()))
