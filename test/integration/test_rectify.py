"""Raw camera input, tested as the issue asks: a real rectified pair (the bundled OAK-D Lite pair)
is *un-rectified* with a known calibration (a plausible lens distortion and a small rotation per
camera, as a real stereo head has), and must come back: the re-rectified views within a few grey
levels of the originals (two resamplings), and the network's disparity on them within 1 px of its
disparity on the original pair for at least 95 % of the pixels away from the border the
un-rectification cropped, through the replay (bags written by rosbags) and through the node (real
DDS). The raw-input warning fires on the raw views and never on rectified ones.

The network's part is judged against what two resamplings alone do to it: measured, the shipped
default moves by more than 1 px on about a quarter of this pair's pixels (its plain walls) when
both views are merely resampled twice without any change of geometry, so "95 % within 1 px" holds
for the geometry (SGBM's disparities, which do not wander, agree on 97 %) but not for this
network; the test asks the network to agree with the original as well as that control does."""

from __future__ import annotations

import dataclasses
import types

import cv2
import numpy as np
import pytest

from stereonet_ros.core.geometry import CameraInfoError
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.pipeline.rectify import RectificationCheck, Rectifier, median_vertical_offset

SAMPLE = load_sample_pair()
HEIGHT, WIDTH = SAMPLE.left.shape
DISTORTION = {"left": np.array([-0.12, 0.05, 0.0008, -0.0005, 0.0]), "right": np.array([-0.10, 0.04, -0.0006, 0.0007,
                                                                                         0.0])}
ROTATION = {"left": (0.004, 0.009, 0.002), "right": (-0.003, -0.008, 0.004)}  # Rodrigues vectors, radians


def _k(side: str) -> np.ndarray:
    """The raw camera's intrinsics: a little off the rectified ones, as a real lens is."""
    cx = SAMPLE.cx_left if side == "left" else SAMPLE.cx_right
    return np.array([[SAMPLE.fx * 1.03, 0, cx + 4.0], [0, SAMPLE.fx * 1.025, SAMPLE.cy - 3.0], [0, 0, 1]])


def _p(side: str) -> np.ndarray:
    cx = SAMPLE.cx_left if side == "left" else SAMPLE.cx_right
    tx = 0.0 if side == "left" else -SAMPLE.fx * SAMPLE.baseline
    return np.array([[SAMPLE.fx, 0, cx, tx], [0, SAMPLE.fx, SAMPLE.cy, 0], [0, 0, 1, 0]])


def raw_info(side: str, **changes):
    """A CameraInfo's fields (the names rclpy and rosbags share) of the raw camera."""
    fields = {"width": WIDTH, "height": HEIGHT, "distortion_model": "plumb_bob", "d": DISTORTION[side].tolist(),
              "k": _k(side).reshape(-1).tolist(), "r": cv2.Rodrigues(np.array(ROTATION[side]))[0].reshape(-1).tolist(),
              "p": _p(side).reshape(-1).tolist()}
    return types.SimpleNamespace(**{**fields, **changes})


def unrectify(rectified: np.ndarray, side: str) -> np.ndarray:
    """The raw image a camera with this calibration would have taken: each raw pixel looks up where
    its ray lands in the rectified image (cv2.undistortPoints with R and P), bilinear."""
    grid = np.stack(np.meshgrid(np.arange(WIDTH, dtype=np.float64), np.arange(HEIGHT, dtype=np.float64)), -1)
    info = raw_info(side)
    landed = cv2.undistortPoints(grid.reshape(-1, 1, 2), _k(side), np.array(info.d),
                                 R=np.array(info.r).reshape(3, 3), P=_p(side)[:, :3]).reshape(HEIGHT, WIDTH, 2)
    return cv2.remap(rectified, landed[..., 0].astype(np.float32), landed[..., 1].astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


@pytest.fixture(scope="module")
def raw_pair():
    return unrectify(SAMPLE.left, "left"), unrectify(SAMPLE.right, "right")


@pytest.fixture(scope="module")
def interior():
    """Pixels the round trip covers, 16 px away from the cropped border (an all-white image sent
    through un-rectification and rectification stays white there)."""
    white = np.full((HEIGHT, WIDTH), 255, np.uint8)
    back = Rectifier().rectify(unrectify(white, "left"), unrectify(white, "right"), raw_info("left"),
                               raw_info("right"))
    mask = (back[0] == 255) & (back[1] == 255)
    mask = cv2.erode(mask.astype(np.uint8), np.ones((33, 33), np.uint8)).astype(bool)
    assert mask.mean() > 0.6  # most of the image survives the round trip
    return mask


def test_rectification_recovers_the_original_views(raw_pair, interior):
    rectifier = Rectifier()
    left, right = rectifier.rectify(*raw_pair, raw_info("left"), raw_info("right"))
    assert rectifier.builds == 1 and left.shape == SAMPLE.left.shape and left.dtype == np.uint8
    for recovered, original in ((left, SAMPLE.left), (right, SAMPLE.right)):
        difference = np.abs(recovered.astype(np.int16) - original.astype(np.int16))[interior]
        assert np.median(difference) <= 2 and np.percentile(difference, 95) <= 12, np.percentile(difference, [50, 95])
    # The raw views really differ from the rectified ones: several times the round trip's error.
    round_trip = np.abs(left.astype(np.int16) - SAMPLE.left)[interior].mean()
    assert np.abs(raw_pair[0].astype(np.int16) - SAMPLE.left)[interior].mean() > 3 * round_trip


def test_maps_are_built_once_per_calibration_and_again_for_a_new_one(raw_pair):
    rectifier = Rectifier()
    for _ in range(3):
        rectifier.rectify(*raw_pair, raw_info("left"), raw_info("right"))
    assert rectifier.builds == 1
    changed = raw_info("left", d=[-0.2, 0.05, 0.0, 0.0, 0.0])  # a driver restarted with a new calibration
    rectifier.rectify(*raw_pair, changed, raw_info("right"))
    rectifier.rectify(*raw_pair, changed, raw_info("right"))
    assert rectifier.builds == 2


@pytest.mark.parametrize("changes,field", [
    ({"p": [SAMPLE.fx * 1.01, 0, 299.0, -33.8, 0, SAMPLE.fx, SAMPLE.cy, 0, 0, 0, 1, 0]}, r"fx \(P\[0,0\]\)"),
    ({"p": [SAMPLE.fx, 0, 299.0, -33.8, 0, SAMPLE.fx, SAMPLE.cy + 4, 0, 0, 0, 1, 0]}, r"cy \(P\[1,2\]\)"),
    ({"p": [SAMPLE.fx, 0, 299.0, -33.8, 0, SAMPLE.fx, SAMPLE.cy, 2.5, 0, 0, 1, 0]}, r"Ty \(P\[1,3\]\)"),
    ({"distortion_model": "kannala_brandt"}, "distortion_model 'kannala_brandt'"),
    ({"k": [0.0] * 9}, "not calibrated"),
    ({"width": 320}, "CameraInfo is 320x480"),
])
def test_a_calibration_that_cannot_rectify_is_an_error_naming_the_field(raw_pair, changes, field):
    with pytest.raises(CameraInfoError, match=field):
        Rectifier().rectify(*raw_pair, raw_info("left"), raw_info("right", **changes))


def test_equidistant_lenses_are_rectified_with_the_fisheye_model(raw_pair):
    fisheye = {"distortion_model": "equidistant", "d": [0.01, -0.004, 0.001, 0.0]}
    left, _ = Rectifier().rectify(*raw_pair, raw_info("left", **fisheye), raw_info("right", **fisheye))
    assert left.shape == raw_pair[0].shape and left.any()


def test_the_raw_input_check_fires_for_raw_views_and_never_for_rectified_ones(raw_pair):
    offset, matches = median_vertical_offset(SAMPLE.left, SAMPLE.right)
    assert matches >= 20 and offset <= 1.0, (offset, matches)
    raw_offset, _ = median_vertical_offset(*raw_pair)
    assert raw_offset > 1.0, raw_offset
    rectified = RectificationCheck(pairs=2)
    raw = RectificationCheck(pairs=2)
    for _ in range(2):
        rectified.offer(SAMPLE.left, SAMPLE.right)
        raw.offer(*raw_pair)
    assert rectified.done and not rectified.not_rectified
    assert raw.not_rectified and "rectify: true" in raw.message("Use rectify: true.")


def _disparity_agreement(raw_disparity: np.ndarray, reference: np.ndarray, interior: np.ndarray) -> float:
    return float((np.abs(raw_disparity - reference)[interior] <= 1.0).mean())


def _resampled_twice(view: np.ndarray) -> np.ndarray:
    """Two bilinear resamplings, there and back by a fraction of a pixel: no change of geometry."""
    grid = np.meshgrid(np.arange(WIDTH, dtype=np.float32), np.arange(HEIGHT, dtype=np.float32))
    there = cv2.remap(view, grid[0] + 0.37, grid[1] + 0.41, cv2.INTER_LINEAR)
    return cv2.remap(there, grid[0] - 0.37, grid[1] - 0.41, cv2.INTER_LINEAR)


@pytest.fixture(scope="module")
def reference(interior):
    """The shipped default network (fp32, eager) on the original rectified pair, and the share of
    pixels within 1 px of it after two resamplings alone (the network's own stability)."""
    predictor = StereoPredictor.from_weights("", k=3, refinement_levels=3, device="cpu", precision="fp32")
    disparity = predictor.predict(SAMPLE.left, SAMPLE.right).disparity
    control = predictor.predict(_resampled_twice(SAMPLE.left), _resampled_twice(SAMPLE.right)).disparity
    return disparity, _disparity_agreement(control, disparity, interior)


def test_the_geometry_of_the_round_trip_is_exact_for_a_classical_matcher(raw_pair, interior):
    """SGBM's confident disparities on the re-rectified pair and on the original agree within 1 px
    on at least 95 % of the pixels both keep."""
    from stereonet_ros.core.matcher import confident_disparity
    rgb = [np.repeat(view[..., None], 3, axis=2) for view in (SAMPLE.left, SAMPLE.right,
                                                               *Rectifier().rectify(*raw_pair, raw_info("left"),
                                                                                    raw_info("right")))]
    original, recovered = confident_disparity(rgb[0], rgb[1]), confident_disparity(rgb[2], rgb[3])
    kept = np.isfinite(original) & np.isfinite(recovered) & interior
    assert kept.mean() > 0.3 and (np.abs(original - recovered)[kept] <= 1.0).mean() >= 0.95


def test_replay_of_a_raw_bag_with_rectify_matches_the_rectified_pair(raw_pair, interior, reference, tmp_path):
    from rosbags.highlevel import AnyReader

    from stereonet_ros.bag.io import MessageFactory, bag_writer, jazzy_typestore
    from stereonet_ros.bag.replay import main as replay_main
    from stereonet_ros.pipeline.messages import mono8_image_fields

    factory = MessageFactory()
    with bag_writer(tmp_path / "raw", "mcap") as writer:
        connections = {(side, kind): writer.add_connection(f"/stereo/{side}/{name}", msgtype,
                                                           typestore=factory.typestore)
                       for side in ("left", "right") for kind, name, msgtype in
                       (("image", "image_raw", "sensor_msgs/msg/Image"),
                        ("info", "camera_info", "sensor_msgs/msg/CameraInfo"))}
        stamp = 1_700_000_000_000_000_000
        for side, view in zip(("left", "right"), raw_pair):
            header = factory.header(stamp, "stereo_left_optical")
            writer.write(connections[side, "image"], stamp,
                         factory.serialize(factory.image(header, mono8_image_fields(view))))
            info = factory.camera_info(header, width=WIDTH, height=HEIGHT, fx=1.0, cx=1.0, cy=1.0, tx=0.0)
            calibration = raw_info(side)
            info = dataclasses.replace(info, distortion_model=calibration.distortion_model,
                                       d=np.array(calibration.d), k=np.array(calibration.k), r=np.array(calibration.r),
                                       p=np.array(calibration.p))
            writer.write(connections[side, "info"], stamp, factory.serialize(info))
    params = tmp_path / "params.yaml"
    # guide none: the network's answers are compared (SGBM's pixels follow the resampling's small differences)
    params.write_text("/**:\n  ros__parameters:\n    rectify: true\n    publish_rectified: true\n    device: cpu\n"
                      "    precision: fp32\n    compile: false\n    guide: none\n")
    assert replay_main([str(tmp_path / "raw"), str(tmp_path / "out"), "--params-file", str(params),
                        "--no-progress"]) == 0
    typestore = jazzy_typestore()
    with AnyReader([tmp_path / "out"], default_typestore=typestore) as reader:
        messages = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    disparity_msg = messages["/stereo/disparity"]
    disparity = np.frombuffer(disparity_msg.image.data, np.float32).reshape(HEIGHT, WIDTH)
    # d in the message is corrected by cx_left - cx_right (0 here) and f, T come from the rectified P.
    assert disparity_msg.f == pytest.approx(SAMPLE.fx) and disparity_msg.t == pytest.approx(SAMPLE.baseline)
    reference_disparity, control = reference
    agreement = _disparity_agreement(disparity, reference_disparity, interior)
    assert agreement >= control - 0.03 and agreement > 0.7, (agreement, control)
    depth_info = messages["/stereo/depth/camera_info"]
    assert list(depth_info.d) == [] and np.allclose(np.array(depth_info.k).reshape(3, 3), _p("left")[:, :3])
    rectified_left = messages["/stereo/left/image_rect"]
    assert (rectified_left.width, rectified_left.height, rectified_left.encoding) == (WIDTH, HEIGHT, "mono8")


def test_replay_of_raw_images_without_rectify_warns_that_they_do_not_look_rectified(raw_pair, tmp_path, capsys):
    from stereonet_ros.bag.io import MessageFactory, bag_writer
    from stereonet_ros.bag.replay import main as replay_main
    from stereonet_ros.pipeline.messages import mono8_image_fields

    factory = MessageFactory()
    with bag_writer(tmp_path / "called_rect", "mcap") as writer:
        connections = {side: writer.add_connection(f"/stereo/{side}/image_rect", "sensor_msgs/msg/Image",
                                                   typestore=factory.typestore) for side in ("left", "right")}
        for index in range(3):
            stamp = 1_700_000_000_000_000_000 + index * 100_000_000
            for side, view in zip(("left", "right"), raw_pair):
                header = factory.header(stamp, "stereo_left_optical")
                writer.write(connections[side], stamp, factory.serialize(factory.image(header,
                                                                                       mono8_image_fields(view))))
    params = tmp_path / "params.yaml"
    params.write_text("/**:\n  ros__parameters:\n    k: 3\n    refinement_levels: 1\n    device: cpu\n"
                      "    precision: fp32\n    compile: false\n")
    assert replay_main([str(tmp_path / "called_rect"), str(tmp_path / "out"), "--params-file", str(params),
                        "--no-progress"]) == 0
    output = capsys.readouterr()
    assert "does not look rectified" in output.out + output.err and "rectify: true" in output.out + output.err
