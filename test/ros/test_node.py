"""The node over real loopback DDS: fields, depth, sync, bad input, load, start-up."""

from __future__ import annotations

import array
import os
import pathlib
import queue
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from ros_helpers import (
    BASELINE,
    CONSTANT_D,
    CONSTANT_DISPARITY,
    CX_LEFT,
    CX_RIGHT,
    FX,
    RELIABLE,
    Driver,
    Rig,
    ended,
    make_image,
    make_info,
    replaceable_publisher,
    stamp_ns,
    wait_until,
    write_constant_checkpoint,
)
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from stereonet_ros.core.checkpoint import save_checkpoint
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.health import FIRST_FRAMES

REPO = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("weights") / "constant_k3_single.pt")


@pytest.fixture
def rig_factory(context, checkpoint):
    rigs = []

    def make(**params):
        rigs.append(Rig(context, checkpoint, **params))
        return rigs[-1]
    yield make
    for rig in rigs:
        rig.close()


def test_outputs_carry_every_field(rig_factory):
    rig = rig_factory()
    stamp = 1_700_000_000_123_456_789
    rig.send(stamp)
    assert rig.out.wait_for(1, "disparity") and rig.out.wait_for(1, "depth/image")
    assert rig.out.wait_for(1, "confidence") and rig.out.wait_for(1, "depth/camera_info")
    disparity = rig.out.messages["disparity"][0]
    offset = CX_LEFT - CX_RIGHT
    assert stamp_ns(disparity) == stamp and disparity.header.frame_id == "left_optical"
    assert disparity.f == pytest.approx(FX) and disparity.t == pytest.approx(BASELINE)
    assert disparity.min_disparity == pytest.approx(-offset)
    assert disparity.max_disparity == pytest.approx(CONSTANT_D - offset)
    assert disparity.delta_d == pytest.approx(0.25)
    window = disparity.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == (0, 0, 96, 64)
    image = disparity.image
    assert (image.encoding, image.width, image.height, image.step) == ("32FC1", 96, 64, 96 * 4)
    assert stamp_ns(image) == stamp
    values = np.frombuffer(image.data, dtype=np.float32).reshape(64, 96)
    np.testing.assert_allclose(values, CONSTANT_DISPARITY - offset, atol=1e-3)

    depth_msg = rig.out.messages["depth/image"][0]
    assert depth_msg.encoding == "32FC1" and stamp_ns(depth_msg) == stamp
    depth = np.frombuffer(depth_msg.data, dtype=np.float32).reshape(64, 96)
    np.testing.assert_allclose(depth, FX * BASELINE / values, rtol=1e-5)
    info = rig.out.messages["depth/camera_info"][0]
    assert stamp_ns(info) == stamp and info.header.frame_id == "left_optical"
    assert list(info.p) == list(make_info(stamp, side="left").p)
    confidence_msg = rig.out.messages["confidence"][0]
    confidence = np.frombuffer(confidence_msg.data, dtype=np.float32)
    assert stamp_ns(confidence_msg) == stamp and confidence.min() >= 0 and confidence.max() <= 1
    status = rig.node.status()
    # missing_camera_info may be counted: topics are not ordered against each other, so a pair can
    # arrive before its CameraInfo and wait for it (by design); nothing else may go wrong.
    assert status["frames"] == 1 and set(status["errors"]) <= {"missing_camera_info"}, status
    assert all(status[f"{name}_ms_median"] > 0 for name in ("decode", "inference", "frame", "pipeline")), status


def test_point_cloud_and_confidence_masking(rig_factory):
    """points2: organised, x/y/z/rgb float32 in the left optical frame with the left stamp, Z equal
    to the depth image. confidence_threshold, changed at run time, invalidates disparity, depth
    and cloud together and leaves the confidence image alone."""
    rig = rig_factory(publish_points=True)
    stamp = 70_000_000_000
    rig.send(stamp)
    assert rig.out.wait_for(1, "points2") and rig.out.wait_for(1, "depth/image") and rig.out.wait_for(1, "confidence")
    cloud = rig.out.messages["points2"][0]
    assert stamp_ns(cloud) == stamp and cloud.header.frame_id == "left_optical"
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step, cloud.is_dense) == (64, 96, 16, 96 * 16,
                                                                                              False)
    assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == [
        ("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("rgb", 12, 7, 1)]
    points = np.frombuffer(cloud.data, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    points = points.reshape(64, 96)
    depth = np.frombuffer(rig.out.messages["depth/image"][0].data, dtype=np.float32).reshape(64, 96)
    np.testing.assert_allclose(points["z"], depth, rtol=1e-6)
    assert points["x"][10, 90] == pytest.approx((90 - CX_LEFT) * depth[10, 90] / FX, rel=1e-5)
    grey = np.frombuffer(make_image(stamp, seed=1).data, np.uint8).reshape(64, 96).astype(np.uint32)
    np.testing.assert_array_equal(points["rgb"], (grey << 16) | (grey << 8) | grey)

    confidence = np.frombuffer(rig.out.messages["confidence"][0].data, dtype=np.float32)
    threshold = min(float(confidence.max()) * 2, 1.0)  # above every pixel's confidence
    assert rig.node.set_parameters([Parameter("confidence_threshold", value=threshold)])[0].successful
    rig.send(stamp + 100_000_000)
    assert rig.out.wait_for(2, "points2") and rig.out.wait_for(2, "depth/image") and rig.out.wait_for(2, "disparity")
    masked = rig.out.messages["disparity"][1]
    assert (np.frombuffer(masked.image.data, np.float32) == masked.min_disparity - 1).all()
    assert np.isnan(np.frombuffer(rig.out.messages["depth/image"][1].data, np.float32)).all()
    masked_points = np.frombuffer(rig.out.messages["points2"][1].data, np.float32).reshape(-1, 4)
    assert np.isnan(masked_points[:, :3]).all()
    assert rig.out.wait_for(2, "confidence")
    np.testing.assert_array_equal(np.frombuffer(rig.out.messages["confidence"][1].data, np.float32), confidence)


@pytest.fixture(scope="module")
def random_checkpoint(tmp_path_factory):
    """Untrained but input-dependent weights: a different image gives a different disparity."""
    torch.manual_seed(3)
    model = build_stereonet(k=3, refinement_levels=1, max_disparity=CONSTANT_D, channels=8)
    return save_checkpoint(tmp_path_factory.mktemp("random") / "random.pt", model.eval())


def _compressed(stamp, image: np.ndarray, fmt: str, *, data: bytes | None = None) -> CompressedImage:
    msg = CompressedImage(format=f"mono8; {fmt} compressed mono8")
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    msg.header.frame_id = "left_optical"
    if data is None:
        ok, encoded = cv2.imencode(".png" if fmt == "png" else ".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        data = encoded.tobytes()
    msg.data = array.array("B", data)
    return msg


def test_compressed_input_matches_raw_within_the_codec_and_survives_a_corrupt_payload(rig_factory,
                                                                                      random_checkpoint):
    """image_transport compressed: png gives the raw pair's disparity, jpeg the disparity of what
    the jpeg decodes to (close to raw); a truncated payload skips its pair with an error naming
    the side, and the next good pair is answered."""
    rig = rig_factory(image_transport="compressed", weights=str(random_checkpoint), precision="fp32")
    rng = np.random.default_rng(5)
    left = cv2.GaussianBlur(rng.integers(0, 256, (64, 96), dtype=np.uint8), (0, 0), 1.5)
    right = np.roll(left, -6, axis=1)
    predictor = StereoPredictor.from_checkpoint(random_checkpoint, device="cpu", max_disparity=CONSTANT_D)
    raw = predictor.predict(left, right).disparity - (CX_LEFT - CX_RIGHT)
    decoded = [cv2.imdecode(np.frombuffer(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1], np.uint8),
                            cv2.IMREAD_UNCHANGED) for image in (left, right)]
    jpeg = predictor.predict(*decoded).disparity - (CX_LEFT - CX_RIGHT)
    for index, (fmt, expected) in enumerate((("png", raw), ("jpeg", jpeg))):
        stamp = 80_000_000_000 + index * 100_000_000
        rig.send(stamp, left=_compressed(stamp, left, fmt), right=_compressed(stamp, right, fmt))
        assert rig.out.wait_for(index + 1, "disparity"), fmt
        got = np.frombuffer(rig.out.messages["disparity"][index].image.data, np.float32).reshape(64, 96)
        np.testing.assert_allclose(got, expected, atol=1e-3, err_msg=fmt)
    assert np.median(np.abs(jpeg - raw)) < 0.5  # the codec's loss, as the network sees it
    stamp = 81_000_000_000
    good = _compressed(stamp, left, "png")
    rig.send(stamp, left=_compressed(stamp, left, "png", data=bytes(good.data)[:40]),
             right=_compressed(stamp, right, "png"))
    assert wait_until(lambda: rig.node.status()["errors"].get("bad_image", 0) == 1)
    rig.send(stamp + 100_000_000, left=_compressed(stamp + 100_000_000, left, "png"),
             right=_compressed(stamp + 100_000_000, right, "png"))
    assert rig.out.wait_for(3, "disparity")
    assert stamp_ns(rig.out.messages["disparity"][2]) == stamp + 100_000_000


class Diagnostics:
    """What arrives on /diagnostics from the node under test."""

    def __init__(self, node):
        self.lock, self.statuses = threading.Lock(), []
        node.create_subscription(DiagnosticArray, "/diagnostics", self._store, RELIABLE)

    def _store(self, msg):
        with self.lock:
            self.statuses.extend(s for s in msg.status if s.name.startswith("stereonet_node"))

    def latest(self, level, text):
        with self.lock:
            return next((s for s in reversed(self.statuses) if s.level == bytes([level]) and text in s.message), None)

    def send_until(self, level, text, send, *, timeout=30.0):
        """Keep sending (a pair every 0.2 s) until a status of ``level`` arrives; returns it. The
        judgement is over a sliding window, so older events must age out first."""
        deadline, stamp = time.monotonic() + timeout, 0
        while time.monotonic() < deadline:
            if (status := self.latest(level, text)) is not None:
                return status
            send(stamp)
            stamp += 1
            wait_until(lambda: self.latest(level, text) is not None, timeout=0.2)
        with self.lock:
            raise AssertionError(f"no level {level}; last: {[(s.level, s.message) for s in self.statuses[-3:]]}")


def test_diagnostics_report_ok_warn_and_error_with_an_actionable_message(rig_factory):
    """OK while pairs are answered; ERROR when every recent pair fails; WARN when pairs arrive and
    nothing is published (the model held on purpose). About once a second, on /diagnostics."""
    rig = rig_factory(status_period=1.0)
    diagnostics = Diagnostics(rig.peer)
    base = 90_000_000_000
    ok = diagnostics.send_until(0, "frames/s published", lambda i: rig.send(base + i * 10_000_000))
    values = {kv.key: kv.value for kv in ok.values}
    assert values["variant"] == "k3_single" and values["device"] == "cpu"
    assert {"input pairs/s", "published/s", "latency median ms", "latency max ms", "precision"} <= set(values)

    def bad(i):
        stamp = base + 10_000_000_000 + i * 10_000_000
        rig.send(stamp, right=make_image(stamp, width=80, seed=2))  # left 96 wide, right 80: the pair fails
    error = diagnostics.send_until(2, "every input pair", bad)
    assert "size_mismatch" in error.message

    release = threading.Event()
    infer = rig.node.pipeline.infer
    rig.node.pipeline.infer = lambda prepared, **options: (release.wait(timeout=60), infer(prepared, **options))[1]
    try:
        diagnostics.send_until(1, "nothing was published", lambda i: rig.send(base + 20_000_000_000 + i * 10_000_000))
    finally:
        release.set()


def test_a_cpu_without_native_bf16_says_why_it_runs_fp32_and_what_helps(rig_factory, monkeypatch):
    """Precision auto on a CPU without native bf16 (made so here, whatever this CPU is): fp32, and
    ~/status and /diagnostics say why, the first frames' median time and what helps, at level OK."""
    for module in ("stereonet_ros.core.predictor", "stereonet_ros.pipeline.health"):
        monkeypatch.setattr(f"{module}.native_bf16_cpu", lambda: False)
    rig = rig_factory(precision="auto", status_period=1.0)
    status = rig.node.status()
    assert status["precision"] == "fp32" and "no native bf16" in status["precision_reason"]
    assert "input_scale" in status["speed_advice"] and status["first_frames_inference_ms"] is None
    diagnostics = Diagnostics(rig.peer)
    for index in range(FIRST_FRAMES):
        rig.send(95_000_000_000 + index * 10_000_000)
        assert rig.out.wait_for(index + 1, "disparity")
    assert rig.node.status()["first_frames_inference_ms"] > 0
    with diagnostics.lock:  # only reports published from now on, which hold the first frames' median
        diagnostics.statuses.clear()
    ok = diagnostics.send_until(0, "frames/s published", lambda i: rig.send(96_000_000_000 + i * 10_000_000))
    values = {kv.key: kv.value for kv in ok.values}
    assert "no native bf16" in values["precision why"]
    assert "input_scale 0.25 with matcher_scale 0.5" in values["what helps"]
    assert float(values[f"first {FIRST_FRAMES} frames inference median ms"]) > 0


def test_a_new_image_size_mid_stream_is_served_without_a_restart(rig_factory):
    rig = rig_factory()
    rig.send(97_000_000_000)
    assert rig.out.wait_for(1)
    rig.send(97_100_000_000, width=80, height=48, infos=(make_info(97_100_000_000, side="left", width=80, height=48),
                                                         make_info(97_100_000_000, side="right", width=80,
                                                                   height=48)))
    assert rig.out.wait_for(2)
    second = rig.out.messages["disparity"][1].image
    assert (second.width, second.height) == (80, 48)
    status = rig.node.status()
    assert status["size_changes"] == 1 and status["input_size"] == "80x48", status
    assert set(status["errors"]) <= {"missing_camera_info"}, status  # see test_outputs_carry_every_field


def test_a_publisher_that_comes_back_and_a_subscriber_that_leaves(rig_factory):
    """The camera driver restarts (its publishers go and come back): pairs are picked up again. A
    subscriber that leaves mid-stream costs nothing: with nobody listening, nothing is computed."""
    rig = rig_factory()
    rig.send(98_000_000_000)
    assert rig.out.wait_for(1)
    for name in list(rig.pubs):
        rig.peer.destroy_publisher(rig.pubs[name])
    assert wait_until(lambda: rig.node.count_publishers("left/image_rect") == 0)
    kinds = {"left/image_rect": Image, "right/image_rect": Image, "left/camera_info": CameraInfo,
             "right/camera_info": CameraInfo}
    rig.pubs = {name: replaceable_publisher(rig.peer, kind, name, RELIABLE) for name, kind in kinds.items()}
    assert wait_until(lambda: all(p.get_subscription_count() for p in rig.pubs.values()))
    rig.send(98_100_000_000)
    assert rig.out.wait_for(2)
    for subscription in rig.out.subscriptions:
        rig.peer.destroy_subscription(subscription)
    # Every output's subscriber must be gone from the node's view, not only disparity's: the node
    # computes a frame while any output has a subscriber (this waited on disparity alone and flaked
    # when the depth subscriptions' departure was discovered later).
    outputs = (rig.node.pub_disparity, rig.node.pub_depth, rig.node.pub_depth_info, rig.node.pub_confidence,
               rig.node.pub_points)
    assert wait_until(lambda: all(publisher.get_subscription_count() == 0 for publisher in outputs))
    frames = rig.node.status()["frames"]
    rig.send(98_200_000_000)
    assert wait_until(lambda: rig.node.status()["skipped_no_subscriber"] >= 1)
    assert rig.node.status()["frames"] == frames


def test_exact_sync_pairs_only_equal_stamps(rig_factory):
    rig = rig_factory()
    rig.send(10_000_000_000, right_stamp=10_005_000_000)  # 5 ms apart: no pair when exact
    rig.send(11_000_000_000)
    assert rig.out.wait_for(1)
    time.sleep(0.3)
    assert [stamp_ns(m) for m in rig.out.messages["disparity"]] == [11_000_000_000]


def test_approximate_sync_pairs_within_slop(rig_factory):
    rig = rig_factory(sync="approximate", slop=0.01)
    rig.send(20_000_000_000, right_stamp=20_004_000_000)   # 4 ms: pairs, output carries the left stamp
    assert rig.out.wait_for(1)
    rig.send(21_000_000_000, right_stamp=21_050_000_000)   # 50 ms: beyond slop, no pair
    rig.send(22_000_000_000)
    assert rig.out.wait_for(2)
    time.sleep(0.3)
    assert [stamp_ns(m) for m in rig.out.messages["disparity"]] == [20_000_000_000, 22_000_000_000]


def _info_with_p(stamp, side, p):
    info = make_info(stamp, side=side)
    info.p = [float(v) for v in p]
    return info


def test_bad_inputs_are_reported_and_the_next_good_pair_processed(rig_factory):
    """Each malformed input is refused with an error naming the topic and the problem, and the
    next good pair is answered; with unusable calibration the disparity is still published (in
    pixels, f = t = 0) and the status says why depth is missing."""
    rig = rig_factory()
    good_p = list(make_info(0, side="left").p)
    nan_p = [float("nan")] + good_p[1:]
    outside_p = good_p[:2] + [5000.0] + good_p[3:]
    cases = [
        ("bad_image", "/left/image_rect", lambda s: {"left": make_image(s, encoding="yuv422"),
                                                    "right": make_image(s, encoding="yuv422")}),
        ("bad_image", "/right/image_rect", lambda s: {"right": _with(make_image(s, seed=2), step=50)}),
        ("bad_image", "/left/image_rect", lambda s: {"left": _with(make_image(s, seed=1),
                                                                   data=array.array("B", bytes(100)))}),
        ("bad_image", "/left/image_rect", lambda s: {"left": _with(make_image(s, seed=1), height=10 ** 9,
                                                                   width=10 ** 9, step=10 ** 9)}),
        ("bad_image", "/right/image_rect", lambda s: {"right": _with(make_image(s, seed=2), height=0)}),
        ("size_mismatch", "/left/image_rect, /right/image_rect", lambda s: {"right": make_image(s, width=80)}),
        ("camera_info", "/left/camera_info", lambda s: {"infos": (make_info(s, side="left"),
                                                                 make_info(s, side="right", baseline=0.0))}),
        ("camera_info", "/left/camera_info", lambda s: {"infos": (make_info(s, side="left", width=640),
                                                                 make_info(s, side="right", width=640))}),
        ("camera_info", "NaN or infinity", lambda s: {"infos": (_info_with_p(s, "left", nan_p),
                                                               make_info(s, side="right"))}),
        ("camera_info", "outside the 96x64 image", lambda s: {"infos": (_info_with_p(s, "left", outside_p),
                                                                       make_info(s, side="right"))}),
        ("camera_info", "empty projection", lambda s: {"infos": (_info_with_p(s, "left", [0.0] * 12),
                                                                make_info(s, side="right"))}),
    ]
    for index, (kind, named, make_case) in enumerate(cases):
        stamp = (30 + index) * 1_000_000_000
        before = rig.node.status()["errors"].get(kind, 0)
        rig.send(stamp, **make_case(stamp))
        assert wait_until(lambda: rig.node.status()["errors"].get(kind, 0) > before), (index, kind)
        assert named in rig.node.status()["last_errors"][kind], (index, rig.node.status()["last_errors"][kind])
        if kind == "camera_info":
            assert rig.node.status()["depth_missing"], index
        rig.send(stamp + 500_000_000)  # then a good pair
        assert wait_until(lambda: rig.out.count("depth/image") >= index + 1), f"no depth after case {index}"
    assert rig.node.status()["depth_missing"] == ""  # the good pair had depth again
    # Bad calibration: disparity still published in pixels, marked f = t = 0, never a depth.
    unknown_scale = [m for m in rig.out.messages["disparity"] if m.f == 0.0 and m.t == 0.0]
    assert len(unknown_scale) == 5
    assert len(rig.out.messages["depth/image"]) == len(cases)


def test_big_endian_input_gives_the_same_disparity(rig_factory, random_checkpoint):
    rig = rig_factory(weights=str(random_checkpoint), precision="fp32")
    rng = np.random.default_rng(8)
    left = rng.integers(0, 65535, (64, 96), dtype=np.uint16)
    right = np.roll(left, -4, axis=1)
    for index, order in enumerate(("<", ">")):
        stamp = 99_000_000_000 + index * 100_000_000
        images = []
        for seed, pixels in ((1, left), (2, right)):
            msg = make_image(stamp, seed=seed)
            msg.encoding, msg.step, msg.is_bigendian = "mono16", 96 * 2, int(order == ">")
            msg.data = array.array("B", pixels.astype(order + "u2").tobytes())
            images.append(msg)
        rig.send(stamp, left=images[0], right=images[1])
        assert rig.out.wait_for(index + 1)
    little, big = (np.frombuffer(m.image.data, np.float32) for m in rig.out.messages["disparity"])
    np.testing.assert_array_equal(little, big)


def _with(msg, **fields):
    for name, value in fields.items():
        setattr(msg, name, value)
    return msg


def test_waits_for_missing_camera_info_then_processes(rig_factory):
    rig = rig_factory()
    rig.send(40_000_000_000, info=False)
    assert wait_until(lambda: rig.node.status()["errors"].get("missing_camera_info", 0) > 0)
    assert rig.out.count() == 0
    rig.pubs["left/camera_info"].publish(make_info(40_000_000_000, side="left"))
    rig.pubs["right/camera_info"].publish(make_info(40_000_000_000, side="right"))
    assert rig.out.wait_for(1)
    # Later pairs reuse the latched calibration.
    rig.send(41_000_000_000, info=False)
    assert rig.out.wait_for(2)


def test_model_switch_at_run_time(rig_factory, tmp_path):
    """k, refinement_levels and weights change together at run time: the next DisparityImage comes
    from the new model (K = 4's constant network answers 24 px where K = 3's answers 28). A switch
    to a checkpoint that does not exist is refused at once and the old model keeps answering."""
    rig = rig_factory()
    rig.send(95_000_000_000)
    assert rig.out.wait_for(1)
    k4 = write_constant_checkpoint(tmp_path / "constant_k4_single.pt", k=4, levels=1)
    # Together (as `ros2 param load` or the set_parameters_atomically service does): each alone
    # would pair a checkpoint with the wrong variant and is refused.
    result = rig.node.set_parameters_atomically([Parameter("k", value=4), Parameter("refinement_levels", value=1),
                                                 Parameter("weights", value=str(k4))])
    assert result.successful, result.reason
    assert wait_until(lambda: rig.node.predictor.config.k == 4, timeout=30)
    rig.send(95_100_000_000)
    assert rig.out.wait_for(2)
    values = np.frombuffer(rig.out.messages["disparity"][1].image.data, np.float32)
    np.testing.assert_allclose(values, 24.0 - (CX_LEFT - CX_RIGHT), atol=1e-3)

    missing = rig.node.set_parameters([Parameter("weights", value=str(tmp_path / "missing.pt"))])[0]
    assert not missing.successful and "not found" in missing.reason
    assert rig.node.get_parameter("weights").value == str(k4)
    rig.send(95_200_000_000)
    assert rig.out.wait_for(3)
    np.testing.assert_allclose(np.frombuffer(rig.out.messages["disparity"][2].image.data, np.float32),
                               24.0 - (CX_LEFT - CX_RIGHT), atol=1e-3)


def test_a_model_switch_that_fails_to_build_keeps_the_old_model(rig_factory, tmp_path, monkeypatch):
    """The checkpoint passes the quick checks but building fails (here: made to fail): the old model
    stays, the parameters go back, and the failure is counted."""
    rig = rig_factory()
    import stereonet_ros.ros.node_switch as node_switch

    def broken(params):
        raise RuntimeError("out of memory while building")
    monkeypatch.setattr(node_switch, "predictor_from_params", broken)
    k4 = write_constant_checkpoint(tmp_path / "constant_k4_single.pt", k=4, levels=1)
    result = rig.node.set_parameters_atomically([Parameter("k", value=4), Parameter("weights", value=str(k4))])
    assert result.successful, result.reason
    assert wait_until(lambda: rig.node.status()["errors"].get("model_switch", 0) == 1, timeout=30)
    assert wait_until(lambda: rig.node.get_parameter("k").value == 3)
    assert rig.node.params["k"] == 3 and rig.node.predictor.config.k == 3
    rig.send(96_000_000_000)
    assert rig.out.wait_for(1)
    np.testing.assert_allclose(np.frombuffer(rig.out.messages["disparity"][0].image.data, np.float32),
                               CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)


def test_runtime_parameter_policy(rig_factory):
    rig = rig_factory()
    refused = rig.node.set_parameters([Parameter("device", value="cuda")])[0]
    assert not refused.successful and "restart the node" in refused.reason
    # k alone would pair the k=3 checkpoint with k=4: refused at once, naming both.
    refused = rig.node.set_parameters([Parameter("k", value=4)])[0]
    assert not refused.successful and "k=3 but k=4 was requested" in refused.reason
    assert rig.node.params["k"] == 3 and rig.node.get_parameter("k").value == 3
    accepted = rig.node.set_parameters([Parameter("max_depth", value=3.0)])[0]
    assert accepted.successful and rig.node.params["max_depth"] == 3.0
    rig.send(50_000_000_000)
    assert rig.out.wait_for(1, "depth/image")
    depth = np.frombuffer(rig.out.messages["depth/image"][0].data, dtype=np.float32)
    expected = FX * BASELINE / (CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT))  # ~2.0 m, inside the limit
    assert np.nanmax(depth) == pytest.approx(expected, rel=1e-4)
    rig.node.set_parameters([Parameter("max_depth", value=1.0)])
    rig.send(51_000_000_000)
    assert rig.out.wait_for(2, "depth/image")
    assert np.isnan(np.frombuffer(rig.out.messages["depth/image"][1].data, dtype=np.float32)).all()


def test_depth_in_millimetres_when_asked_at_run_time(rig_factory):
    """depth_encoding 16UC1: the same depth, rounded to millimetres, 0 where invalid."""
    rig = rig_factory()
    rig.send(52_000_000_000)
    assert rig.out.wait_for(1, "depth/image")
    metres = np.frombuffer(rig.out.messages["depth/image"][0].data, dtype=np.float32).reshape(64, 96)
    assert rig.node.set_parameters([Parameter("depth_encoding", value="16UC1")])[0].successful
    rig.send(53_000_000_000)
    assert rig.out.wait_for(2, "depth/image")
    msg = rig.out.messages["depth/image"][1]
    assert (msg.encoding, msg.step, stamp_ns(msg)) == ("16UC1", 96 * 2, 53_000_000_000)
    millimetres = np.frombuffer(msg.data, dtype=np.uint16).reshape(64, 96)
    np.testing.assert_array_equal(millimetres, np.rint(metres * 1000).astype(np.uint16))
    assert rig.node.set_parameters([Parameter("max_depth", value=1.0)])[0].successful  # every pixel beyond it
    rig.send(54_000_000_000)
    assert rig.out.wait_for(3, "depth/image")
    assert not np.frombuffer(rig.out.messages["depth/image"][2].data, dtype=np.uint16).any()
    refused = rig.node.set_parameters([Parameter("depth_encoding", value="16UC2")])[0]
    assert not refused.successful and "32FC1" in refused.reason


def test_load_keeps_newest_and_counts_drops(rig_factory):
    """Inputs faster than the model: while the worker is busy, each new pair replaces the waiting
    one (counted as dropped), so the next output is the newest pair, never a backlog. The model is
    held busy on purpose (an event), so the test does not depend on how fast this machine is."""
    rig = rig_factory()
    infer = rig.node.pipeline.infer
    busy, release = threading.Event(), threading.Event()

    def held_infer(prepared, **options):
        if not busy.is_set():
            busy.set()
            assert release.wait(timeout=30), "the test never released the worker"
        return infer(prepared, **options)
    rig.node.pipeline.infer = held_infer
    first = 60_000_000_000
    rig.send(first)
    assert busy.wait(timeout=20), "the first pair never reached the model"
    # While the worker holds the first pair, 20 more arrive; only the newest may wait.
    stamps = [first + (i + 1) * 10_000_000 for i in range(20)]
    for index, stamp in enumerate(stamps):
        rig.send(stamp)
        assert wait_until(lambda: rig.node.status()["received"]["right"] >= index + 2), "pair not received"
    assert wait_until(lambda: rig.node.status()["dropped_stale"] == len(stamps) - 1), rig.node.status()
    release.set()
    assert rig.out.wait_for(2)
    assert [stamp_ns(m) for m in rig.out.messages["disparity"]] == [first, stamps[-1]]
    assert rig.node.status()["dropped_stale"] == len(stamps) - 1


def run_node(args, timeout=60, env_extra=None):
    env = {**os.environ, **(env_extra or {})}
    return subprocess.Popen([sys.executable, "-m", "stereonet_ros.ros.node", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_entry_point_with_params_file_across_processes(tmp_path, context):
    weights = write_constant_checkpoint(tmp_path / "k3_l2.pt", levels=2)
    params = tmp_path / "params.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 2\n    max_disparity: {CONSTANT_D}\n"
                      f"    weights: {weights}\n    device: cpu\n    qos_reliability: reliable\n    compile: false\n"
                      "    input_scale: 1\n    adapt_minutes: 2\n")  # integers for decimals, as people write them
    with ended(run_node(["--ros-args", "--params-file", str(params), "-r", "__ns:=/cam"])) as process:
        driver = Driver(context, namespace="/cam", name="cross_process_peer")
        try:
            assert wait_until(driver.connected, timeout=60)
            for index in range(3):
                # One pair at a time: a pair arriving while the model is busy would (by design)
                # replace the waiting one, and this test is about pairing across processes.
                driver.send((70 + index) * 1_000_000_000)
                assert driver.out.wait_for(index + 1, timeout=60), f"no output for pair {index}"
            assert [stamp_ns(m) for m in driver.out.messages["disparity"]] == [70_000_000_000, 71_000_000_000,
                                                                               72_000_000_000]
            assert driver.out.messages["disparity"][0].t == pytest.approx(BASELINE)
        finally:
            driver.close()
        process.send_signal(2)  # SIGINT: clean shutdown, no hang
        output, _ = process.communicate(timeout=20)
    assert process.returncode == 0, output
    assert "StereoNet k3_l2 (K=3, refinement_levels=2" in output


@pytest.mark.parametrize("yaml_line,message", [
    ("k: 5", "parameter 'k' = 5 is invalid: expected an integer in [3, 4]"),
    ("k: three", "parameter 'k' = 'three' is invalid: expected an integer"),
    ("precision: fp64", "precision"),
    ("device: gpu", "device"),
    ("refinement_levels: 4", "refinement_levels=4 exceeds k=3"),
])
def test_invalid_yaml_value_fails_start_up(tmp_path, yaml_line, message):
    params = tmp_path / "bad.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    {yaml_line}\n")
    with ended(run_node(["--ros-args", "--params-file", str(params)])) as process:
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 2, output
    assert "start-up failed" in output and message in output and "Traceback" not in output, output


def test_mismatched_weights_fail_start_up_naming_both(tmp_path, checkpoint):
    with ended(run_node(["--ros-args", "-p", "k:=4", "-p", "refinement_levels:=1", "-p", f"weights:={checkpoint}",
                         "-p", "device:=cpu", "-p", "compile:=false"])) as process:
        output, _ = process.communicate(timeout=60)
    assert process.returncode == 2
    assert "k=3 but k=4 was requested" in output, output


@pytest.mark.parametrize("when", ["ready", "starting"])
def test_sigterm_shuts_down_cleanly(tmp_path, checkpoint, when):
    """SIGTERM (what systemd, docker and launch send) ends the node through its own shutdown path,
    once it is ready and while it is still creating its topics: exit status 0, no traceback; death
    by the signal's default action would give -15 and fail here."""
    arguments = ["--ros-args", "-p", "k:=3", "-p", "refinement_levels:=1", "-p", f"weights:={checkpoint}",
                 "-p", "device:=cpu", "-p", f"max_disparity:={CONSTANT_D}", "-p", "compile:=false"]
    with ended(run_node(arguments)) as process:
        lines: queue.Queue = queue.Queue()
        reader = threading.Thread(target=lambda: [lines.put(line) for line in process.stdout], daemon=True)
        reader.start()
        marker = "ready: waiting for /left/image_rect" if when == "ready" else "StereoNet k3_single"
        seen = []
        while not any(marker in line for line in seen):
            seen.append(lines.get(timeout=60))  # queue.Empty fails the test if the node never gets there
        assert process.poll() is None, "".join(seen)
        process.terminate()
        process.wait(timeout=20)
        reader.join(timeout=10)  # it ends at the end of the node's output
    output = "".join(seen) + "".join(lines.queue)
    assert process.returncode == 0, output
    assert "Traceback" not in output, output
    # Unless the environment names one, the node uses the shipped large shared-memory profile.
    assert "Fast DDS profile: " in output and "fastdds_large_shm.xml" in output, output


def test_auto_qos_follows_the_publishers_and_a_driver_that_restarts_with_other_qos(rig_factory):
    """qos_reliability auto: reliable while every publisher offers reliable; a driver that comes
    back best effort (or a second, best-effort publisher) makes the node re-subscribe best effort,
    and pairs keep flowing; the choice is in ~/status."""
    from ros_helpers import BEST_EFFORT
    rig = rig_factory(qos_reliability="auto")
    assert wait_until(lambda: set(rig.node.input_qos().values()) == {"reliable (auto)"}), rig.node.input_qos()
    rig.send(99_000_000_000)
    assert rig.out.wait_for(1)
    kinds = {"left/image_rect": Image, "right/image_rect": Image, "left/camera_info": CameraInfo,
             "right/camera_info": CameraInfo}
    for name in list(rig.pubs):
        rig.peer.destroy_publisher(rig.pubs[name])
    rig.pubs = {name: replaceable_publisher(rig.peer, kind, name, BEST_EFFORT) for name, kind in kinds.items()}
    assert wait_until(lambda: set(rig.node.input_qos().values()) == {"best_effort (auto)"}), rig.node.input_qos()
    assert wait_until(lambda: all(p.get_subscription_count() for p in rig.pubs.values()))
    time.sleep(0.5)  # best effort: the data endpoints match a little after the graph shows them
    rig.send(99_100_000_000)
    assert rig.out.wait_for(2)
    assert rig.node.status()["input_qos"]["/left/image_rect"] == "best_effort (auto)"
    # Back to one reliable publisher per topic: reliable again.
    for name in list(rig.pubs):
        rig.peer.destroy_publisher(rig.pubs[name])
    rig.pubs = {name: replaceable_publisher(rig.peer, kind, name, RELIABLE) for name, kind in kinds.items()}
    assert wait_until(lambda: set(rig.node.input_qos().values()) == {"reliable (auto)"}), rig.node.input_qos()
    # One best-effort publisher beside a reliable one: best effort, or it would never hear that one.
    extra = replaceable_publisher(rig.peer, Image, "left/image_rect", BEST_EFFORT)
    assert wait_until(lambda: rig.node.input_qos()["/left/image_rect"] == "best_effort (auto)")
    assert rig.node.input_qos()["/right/image_rect"] == "reliable (auto)"
    rig.peer.destroy_publisher(extra)


def test_fixed_qos_is_kept_whatever_the_publishers_offer(rig_factory):
    rig = rig_factory(qos_reliability="best_effort")
    assert set(rig.node.input_qos().values()) == {"best_effort"}
    time.sleep(1.0)  # several refresh periods: nothing changes
    assert set(rig.node.input_qos().values()) == {"best_effort"}


def test_input_scale_at_run_time_keeps_outputs_at_the_input_size_and_consistent(rig_factory):
    """input_scale 0.5: the network sees half the resolution; the constant network then answers
    28 px of the half-size image, i.e. 56 px of the input, and disparity, its range and depth all
    say so at the input's size."""
    rig = rig_factory()
    assert rig.node.set_parameters([Parameter("input_scale", value=0.5)])[0].successful
    rig.send(52_000_000_000)
    assert rig.out.wait_for(1) and rig.out.wait_for(1, "depth/image")
    disparity = rig.out.messages["disparity"][0]
    assert (disparity.image.width, disparity.image.height) == (96, 64)
    values = np.frombuffer(disparity.image.data, np.float32)
    np.testing.assert_allclose(values, 2 * CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)
    assert disparity.max_disparity == pytest.approx(CONSTANT_D / 0.5 - (CX_LEFT - CX_RIGHT))
    depth = np.frombuffer(rig.out.messages["depth/image"][0].data, np.float32)
    np.testing.assert_allclose(depth, FX * BASELINE / (2 * CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT)), rtol=1e-4)
    refused = rig.node.set_parameters([Parameter("input_scale", value=0.1)])[0]
    assert not refused.successful
