"""ROS 2 MCAP reader: write recordings with mcap-ros2-support's writer (colour, depth, camera
info, joint states, actions, instruction), read them back, and check alignment, dropping, and
the errors for truncated files and mislabelled encodings."""

import dataclasses
import json
import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from mcap_ros2.writer import Writer

from vla3d_jax.data.readers.common import (
    ActionMapping,
    CameraSpec,
    ReaderError,
    ros_colour_image,
    ros_depth_image,
)
from vla3d_jax.data.readers.mcap_ros2 import McapConfig, McapView, read_mcap

SEP = "=" * 80 + "\n"
HEADER = (
    f"{SEP}MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    f"{SEP}MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
)
MSGDEFS = {
    "sensor_msgs/msg/Image": "std_msgs/Header header\nuint32 height\nuint32 width\n"
    "string encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n" + HEADER,
    "sensor_msgs/msg/CompressedImage": "std_msgs/Header header\nstring format\nuint8[] data\n"
    + HEADER,
    "sensor_msgs/msg/CameraInfo": "std_msgs/Header header\nuint32 height\nuint32 width\n"
    "string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n"
    "uint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi\n"
    f"{SEP}MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\n"
    "uint32 height\nuint32 width\nbool do_rectify\n" + HEADER,
    "sensor_msgs/msg/JointState": "std_msgs/Header header\nstring[] name\nfloat64[] position\n"
    "float64[] velocity\nfloat64[] effort\n" + HEADER,
    "std_msgs/msg/Float64MultiArray": "std_msgs/MultiArrayLayout layout\nfloat64[] data\n"
    f"{SEP}MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\n"
    f"uint32 data_offset\n{SEP}MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\n"
    "uint32 stride\n",
    "std_msgs/msg/String": "string data\n",
}
H, W, STEPS = 24, 32, 10
K = [40.0, 0.0, 16.0, 0.0, 40.0, 12.0, 0.0, 0.0, 1.0]
T0 = 1_700_000_000_000_000_000  # ns
DT = 100_000_000  # 10 Hz control
JOINTS = ["j1", "j2", "j3"]


def _header(ns):
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": "c"}


def _image(ns, arr, encoding):
    h, w = arr.shape[:2]
    data = arr.tobytes()
    return {
        "header": _header(ns),
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": len(data) // h,
        "data": data,
    }


def _truth(seed=0):
    rng = np.random.default_rng(seed)
    return dict(
        rgb=rng.integers(0, 255, (STEPS, H, W, 3), dtype=np.uint8),
        wrist=rng.integers(0, 255, (STEPS, H, W, 3), dtype=np.uint8),
        depth_mm=rng.integers(200, 3000, (STEPS, H, W)).astype(np.uint16),
        depth_m=rng.uniform(0.2, 3.0, (STEPS, H, W)).astype(np.float32),
        joints=rng.normal(size=(STEPS, 3)),
        actions=np.concatenate([rng.uniform(-1, 1, (STEPS, 6)), rng.uniform(0, 1, (STEPS, 1))], 1),
    )


def write_recording(
    path,
    truth,
    *,
    skip_wrist=(),
    jitter_ns=3_000_000,
    chunk_size=1 << 20,
    mislabel_at=None,
    compressed_wrist=False,
):
    """Control at 10 Hz (joints, actions); cameras jittered by a few ms; wrist frames listed in
    `skip_wrist` are not written; frame `mislabel_at` claims rgb8 for a mono8 buffer."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=None)
        s = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
        w.write_message(
            "/instruction", s["std_msgs/msg/String"], {"data": "open the drawer"}, log_time=T0
        )
        for t in range(STEPS):
            ns = T0 + t * DT
            cam = ns + jitter_ns
            w.write_message(
                "/joint_states",
                s["sensor_msgs/msg/JointState"],
                {
                    "header": _header(ns),
                    "name": JOINTS[::-1],  # reversed on purpose
                    "position": truth["joints"][t][::-1].tolist(),
                },
                log_time=ns,
            )
            w.write_message(
                "/action",
                s["std_msgs/msg/Float64MultiArray"],
                {"data": truth["actions"][t].tolist()},
                log_time=ns + 1000,
            )
            rgb = truth["rgb"][t]
            if t == mislabel_at:
                msg = _image(cam, rgb[..., 0].copy(), "rgb8")
            else:
                msg = _image(cam, rgb[..., ::-1].copy(), "bgr8")
            w.write_message("/cam/color", s["sensor_msgs/msg/Image"], msg, log_time=cam)
            w.write_message(
                "/cam/depth",
                s["sensor_msgs/msg/Image"],
                _image(cam, truth["depth_mm"][t], "16UC1"),
                log_time=cam,
            )
            w.write_message(
                "/cam/info",
                s["sensor_msgs/msg/CameraInfo"],
                {"header": _header(cam), "height": H, "width": W, "k": K},
                log_time=cam,
            )
            if t not in skip_wrist:
                if compressed_wrist:
                    png = cv2.imencode(".png", truth["wrist"][t][..., ::-1])[1].tobytes()
                    msg = {"header": _header(cam), "format": "png", "data": png}
                    kind = "sensor_msgs/msg/CompressedImage"
                else:
                    msg, kind = _image(cam, truth["wrist"][t], "rgb8"), "sensor_msgs/msg/Image"
                w.write_message("/wrist/color", s[kind], msg, log_time=cam)
                w.write_message(
                    "/wrist/depth",
                    s["sensor_msgs/msg/Image"],
                    _image(cam, truth["depth_m"][t], "32FC1"),
                    log_time=cam,
                )
        w.finish()


def _cfg(**kw):
    c2w = np.eye(4)
    c2w[:3, 3] = [0.5, 0.0, 1.0]
    views = (
        McapView("front", "/cam/color", CameraSpec(c2w), "/cam/depth", "/cam/info"),
        McapView(
            "wrist", "/wrist/color", CameraSpec(np.eye(4), np.reshape(K, (3, 3))), "/wrist/depth"
        ),
    )
    kw.setdefault("action_topic", "/action")
    kw.setdefault("instruction_topic", "/instruction")
    kw.setdefault("actions", ActionMapping(raw_is_ee_absolute=True))
    return McapConfig(views=views, joint_topic="/joint_states", joint_names=tuple(JOINTS), **kw)


def test_roundtrip(tmp_path):
    truth = _truth()
    path = tmp_path / "episode_a.mcap"
    write_recording(path, truth, compressed_wrist=True)
    ep = read_mcap(path, _cfg())
    assert ep.episode_id == "episode_a" and ep.instruction == "open the drawer"
    assert ep.views == ("front", "wrist") and ep.num_steps == STEPS
    np.testing.assert_array_equal(ep.frame_steps, np.arange(STEPS))
    np.testing.assert_array_equal(ep.rgb[:, 0], truth["rgb"])  # bgr8 converted
    np.testing.assert_array_equal(ep.rgb[:, 1], truth["wrist"])  # png CompressedImage
    np.testing.assert_allclose(ep.depth[:, 0], truth["depth_mm"] / 1000.0, rtol=1e-6)
    np.testing.assert_allclose(ep.depth[:, 1], truth["depth_m"])
    np.testing.assert_allclose(ep.proprio, truth["joints"], rtol=1e-6)  # reordered by name
    np.testing.assert_allclose(ep.actions, truth["actions"], rtol=1e-6)
    np.testing.assert_allclose(ep.intrinsics[3, 0], np.reshape(K, (3, 3)))
    assert ep.cam2world[0, 0, 0, 3] == 0.5 and ep.control_hz == pytest.approx(10.0)
    assert ep.metadata["dropped_frames"] == {} and ep.metadata["truncated"] is None
    json.dumps(ep.metadata)  # JSON-able, as the schema asks


def test_depth_zero_and_nan_become_inf(tmp_path):
    truth = _truth(1)
    truth["depth_mm"][:, 0, 0] = 0
    truth["depth_m"][:, 1, 1] = np.nan
    truth["depth_m"][:, 2, 2] = 0.0
    path = tmp_path / "holes.mcap"
    write_recording(path, truth)
    ep = read_mcap(path, _cfg())
    assert np.isinf(ep.depth[:, 0, 0, 0]).all()
    assert np.isinf(ep.depth[:, 1, 1, 1]).all() and np.isinf(ep.depth[:, 1, 2, 2]).all()
    assert np.isfinite(ep.depth[:, :, 5:, 5:]).all()


def test_alignment_drops_and_counts_missing_frames(tmp_path):
    truth = _truth(2)
    path = tmp_path / "gaps.mcap"
    write_recording(path, truth, skip_wrist=(3, 7))
    ep = read_mcap(path, _cfg())
    np.testing.assert_array_equal(ep.frame_steps, [0, 1, 2, 4, 5, 6, 8, 9])
    assert ep.metadata["dropped_frames"] == {"no message on /wrist/color": 2}
    np.testing.assert_array_equal(ep.rgb[:, 1], truth["wrist"][[0, 1, 2, 4, 5, 6, 8, 9]])
    strided = read_mcap(path, _cfg(frame_stride=3))
    np.testing.assert_array_equal(strided.frame_steps, [0, 4, 8, 9])  # last frame always kept
    with pytest.raises(
        ReaderError,
        match=r"topic '/cam/color', message 3: no message on "
        r"/wrist/color within 0.02 s of this frame",
    ):
        read_mcap(path, _cfg(missing_frames="error"))
    # Cameras 30 ms late: outside a 20 ms tolerance, so no frame can be aligned.
    path2 = tmp_path / "late.mcap"
    write_recording(path2, truth, jitter_ns=30_000_000)
    with pytest.raises(ReaderError, match="no frame could be aligned"):
        read_mcap(path2, _cfg())
    assert read_mcap(path2, _cfg(tolerance_s=0.04)).num_frames == STEPS


def test_actions_from_next_proprio_and_mapping(tmp_path):
    truth = _truth(3)
    path = tmp_path / "prop.mcap"
    write_recording(path, truth)

    def fk(next_joints, proprio):  # stands in for forward kinematics
        return np.concatenate(
            [next_joints, np.zeros((len(proprio), 3)), np.ones((len(proprio), 1))], 1
        )

    ep = read_mcap(
        path, _cfg(action_topic=None, action_from_next_proprio=True, actions=ActionMapping(fn=fk))
    )
    np.testing.assert_allclose(ep.actions[:-1, :3], truth["joints"][1:], rtol=1e-6)
    np.testing.assert_allclose(ep.actions[-1, :3], truth["joints"][-1], rtol=1e-6)
    with pytest.raises(ReaderError, match="3 dimensions and no mapping was given"):
        read_mcap(
            path, _cfg(action_topic=None, action_from_next_proprio=True, actions=ActionMapping())
        )
    with pytest.raises(ValueError, match="exactly one of action_topic"):
        _cfg(action_from_next_proprio=True)


def test_truncated_file_names_topic_and_message(tmp_path):
    truth = _truth(4)
    path = tmp_path / "cut.mcap"
    write_recording(path, truth, chunk_size=4096)  # many small chunks
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(
        ReaderError,
        match=r"cut\.mcap, topic '/[a-z/_]+', message \d+: the file "
        r"breaks off after this message \(truncated or corrupt",
    ):
        read_mcap(path, _cfg())
    ep = read_mcap(path, _cfg(allow_truncated=True))
    assert 0 < ep.num_steps < STEPS and ep.metadata["truncated"].startswith("after ")
    path.write_bytes(blob[:20])
    with pytest.raises(ReaderError, match="truncated or corrupt before any message"):
        read_mcap(path, _cfg())


def test_mislabelled_encoding_names_topic_and_message(tmp_path):
    path = tmp_path / "mislabelled.mcap"
    write_recording(path, _truth(5), mislabel_at=4)
    with pytest.raises(
        ReaderError,
        match=r"mislabelled\.mcap, topic '/cam/color', message 4: "
        r"encoding 'rgb8' at 32x24 needs rows of 96 bytes",
    ):
        read_mcap(path, _cfg())
    # A colour topic carrying depth, and a missing topic.
    swapped = _cfg()
    views = (dataclasses.replace(swapped.views[0], rgb_topic="/cam/depth"), swapped.views[1])
    with pytest.raises(
        ReaderError,
        match=r"topic '/cam/depth', message 0: colour image encoding "
        r"'16UC1' is a depth encoding",
    ):
        read_mcap(path, dataclasses.replace(swapped, views=views))
    with pytest.raises(ReaderError, match=r"no messages on topics \['/nope'\]; topics in the file"):
        read_mcap(path, _cfg(instruction_topic=None, instruction="x", action_topic="/nope"))


def test_missing_depth_requires_estimator(tmp_path):
    path = tmp_path / "nodepth.mcap"
    write_recording(path, _truth(6))
    cfg = _cfg()
    views = (dataclasses.replace(cfg.views[0], depth_topic=None), cfg.views[1])
    with pytest.raises(ReaderError, match="'front' has no depth_topic and no depth_from_video"):
        read_mcap(path, dataclasses.replace(cfg, views=views))


def _msg(arr, encoding, bigendian=False):
    data = arr.astype(arr.dtype.newbyteorder(">" if bigendian else "<")).tobytes()
    return SimpleNamespace(
        height=arr.shape[0],
        width=arr.shape[1],
        encoding=encoding,
        is_bigendian=int(bigendian),
        step=len(data) // arr.shape[0],
        data=data,
    )


def test_image_encodings():
    rng = np.random.default_rng(7)
    rgba = rng.integers(0, 255, (4, 6, 4), dtype=np.uint8)
    grey = rng.integers(0, 255, (4, 6), dtype=np.uint8)
    img = "sensor_msgs/msg/Image"
    np.testing.assert_array_equal(
        ros_colour_image(_msg(rgba, "rgba8"), img, "f", "/c", 0), rgba[..., :3]
    )
    np.testing.assert_array_equal(
        ros_colour_image(_msg(rgba, "bgra8"), img, "f", "/c", 0), rgba[..., 2::-1]
    )
    np.testing.assert_array_equal(
        ros_colour_image(_msg(grey, "mono8"), img, "f", "/c", 0), np.repeat(grey[..., None], 3, -1)
    )
    # Rows padded past width * channels (step > row) are cropped.
    padded = _msg(np.pad(grey, ((0, 0), (0, 2))), "mono8")
    padded.width = 6
    np.testing.assert_array_equal(ros_colour_image(padded, img, "f", "/c", 0)[..., 0], grey)
    mm = rng.integers(1, 5000, (4, 6)).astype(np.uint16)
    for big in (False, True):
        out = ros_depth_image(_msg(mm, "16UC1", big), img, "f", "/d", 0)
        np.testing.assert_allclose(out, mm / 1000.0, rtol=1e-6)
    with pytest.raises(ReaderError, match=r"f, topic '/d', message 3: negative depth"):
        ros_depth_image(_msg(-np.ones((2, 2), np.float32), "32FC1"), img, "f", "/d", 3)
    with pytest.raises(ReaderError, match="depth image encoding 'rgb8'"):
        ros_depth_image(_msg(rgba[..., :3], "rgb8"), img, "f", "/d", 0)
    # compressed_depth_image_transport: 12-byte header, then a PNG.
    comp = "sensor_msgs/msg/CompressedImage"
    png = cv2.imencode(".png", mm)[1].tobytes()
    header = struct.pack("<iff", 0, 0.0, 0.0)
    msg = SimpleNamespace(format="16UC1; compressedDepth png", data=header + png)
    np.testing.assert_allclose(ros_depth_image(msg, comp, "f", "/d", 0), mm / 1000.0, rtol=1e-6)
    depth = rng.uniform(0.5, 4.0, (4, 6)).astype(np.float32)
    quant_a, quant_b = 100.0, 1 - 100.0 / 10.0  # inverse depth quantisation, max depth 10 m
    q = np.round(quant_a / depth + quant_b).astype(np.uint16)
    q[0, 0] = 0  # no return
    msg = SimpleNamespace(
        format="32FC1; compressedDepth png",
        data=struct.pack("<iff", 0, quant_a, quant_b) + cv2.imencode(".png", q)[1].tobytes(),
    )
    out = ros_depth_image(msg, comp, "f", "/d", 0)
    assert np.isinf(out[0, 0])
    np.testing.assert_allclose(out.ravel()[1:], depth.ravel()[1:], rtol=0.05)
    msg = SimpleNamespace(format="16UC1; compressedDepth png", data=b"short")
    with pytest.raises(ReaderError, match="not header \\+ 16-bit PNG"):
        ros_depth_image(msg, comp, "f", "/d", 0)
