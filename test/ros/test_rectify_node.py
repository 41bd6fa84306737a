"""The node with raw camera input over real DDS: with rectify true it subscribes to image_raw,
rectifies with the calibration and answers as it does for the original rectified pair (see
test/integration/test_rectify.py for how the raw pair is made and why the network is judged
against its own two-resampling control); with rectify false, raw images on image_rect raise the
not-rectified warning in the status and /diagnostics, and rectified ones never do."""

from __future__ import annotations

import array
import pathlib
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.parameter import Parameter
from ros_helpers import RELIABLE, Collector, Spinner, wait_until
from sensor_msgs.msg import CameraInfo, Image

from stereonet_ros.ros.node import StereoNetNode

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "integration"))
from test_rectify import HEIGHT, SAMPLE, WIDTH, raw_info, unrectify  # noqa: E402


def _image(view: np.ndarray, stamp: int) -> Image:
    msg = Image(height=view.shape[0], width=view.shape[1], encoding="mono8", step=view.shape[1],
                data=array.array("B", np.ascontiguousarray(view).tobytes()))
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    msg.header.frame_id = "left_optical"
    return msg


def _info(fields, stamp: int) -> CameraInfo:
    info = CameraInfo(width=fields.width, height=fields.height, distortion_model=fields.distortion_model,
                      d=list(map(float, fields.d)), k=list(map(float, fields.k)), r=list(map(float, fields.r)),
                      p=list(map(float, fields.p)))
    info.header.stamp.sec, info.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    info.header.frame_id = "left_optical"
    return info


class RawRig:
    def __init__(self, context, *, image_name: str, **params) -> None:
        # guide none: the network's answers are compared (SGBM's pixels follow the resampling's small differences)
        overrides = {"device": "cpu", "precision": "fp32", "compile": False, "qos_reliability": "reliable",
                     "guide": "none", **params}
        self.node = StereoNetNode(context=context,
                                  parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = Node("raw_peer", context=context)
        self.pubs = {f"{side}/{kind}": self.peer.create_publisher(msg_type, f"{side}/{kind}", RELIABLE)
                     for side in ("left", "right") for kind, msg_type in ((image_name, Image),
                                                                          ("camera_info", CameraInfo))}
        self.image_name = image_name
        self.out = Collector(self.peer)
        self.rectified = []
        self.peer.create_subscription(Image, "left/image_rect", self.rectified.append, RELIABLE)
        self.diagnostics = []
        self.peer.create_subscription(DiagnosticArray, "/diagnostics", self.diagnostics.append, 10)
        self.spinner = Spinner(self.node, self.peer, context=context)
        assert wait_until(lambda: all(p.get_subscription_count() for p in self.pubs.values())
                          and self.node.pub_disparity.get_subscription_count() > 0), "discovery failed"

    def send(self, views, infos, stamp: int) -> None:
        for side, view, info in zip(("left", "right"), views, infos):
            self.pubs[f"{side}/camera_info"].publish(_info(info, stamp))
            self.pubs[f"{side}/{self.image_name}"].publish(_image(view, stamp))

    def close(self) -> None:
        self.spinner.stop()
        self.node.stop()
        self.node.destroy_node()
        self.peer.destroy_node()


def test_raw_input_with_rectify_answers_as_for_the_rectified_pair(context):
    from test_rectify import _disparity_agreement, _resampled_twice  # the same judgement as the replay's

    from stereonet_ros.core.predictor import StereoPredictor
    raw = (unrectify(SAMPLE.left, "left"), unrectify(SAMPLE.right, "right"))
    rig = RawRig(context, image_name="image_raw", rectify=True, publish_rectified=True)
    try:
        assert rig.node.input_qos()["/left/image_raw"] == "reliable"
        rig.send(raw, (raw_info("left"), raw_info("right")), 50_000_000_000)
        assert rig.out.wait_for(1, timeout=60) and rig.out.wait_for(1, topic="depth/camera_info")
        disparity_msg = rig.out.messages["disparity"][0]
        disparity = np.frombuffer(disparity_msg.image.data, np.float32).reshape(HEIGHT, WIDTH)
        assert disparity_msg.f == pytest.approx(SAMPLE.fx) and disparity_msg.t == pytest.approx(SAMPLE.baseline)
        depth_info = rig.out.messages["depth/camera_info"][0]
        assert list(depth_info.d) == [] and depth_info.k[0] == pytest.approx(SAMPLE.fx)
        assert wait_until(lambda: len(rig.rectified) >= 1)
        assert rig.node.rectifier.builds == 1
    finally:
        rig.close()
    predictor = StereoPredictor.from_weights("", k=3, refinement_levels=3, device="cpu", precision="fp32")
    reference = predictor.predict(SAMPLE.left, SAMPLE.right).disparity
    control = predictor.predict(_resampled_twice(SAMPLE.left), _resampled_twice(SAMPLE.right)).disparity
    interior = np.zeros((HEIGHT, WIDTH), bool)
    interior[60:-60, 80:-80] = True  # well inside what the round trip covers
    agreement = _disparity_agreement(disparity, reference, interior)
    assert agreement >= _disparity_agreement(control, reference, interior) - 0.03 and agreement > 0.7


@pytest.mark.parametrize("rectified", [False, True])
def test_the_not_rectified_warning_fires_only_for_raw_images(context, rectified):
    views = (SAMPLE.left, SAMPLE.right) if rectified else (unrectify(SAMPLE.left, "left"),
                                                           unrectify(SAMPLE.right, "right"))
    rectified_infos = [_info_fields(side) for side in ("left", "right")]
    rig = RawRig(context, image_name="image_rect", k=3, refinement_levels=1, status_period=1.0)
    try:
        for index in range(4):
            rig.send(views, rectified_infos, 60_000_000_000 + index * 100_000_000)
            assert rig.out.wait_for(index + 1, timeout=30)
        warning = rig.node.status()["input_warning"]
        if rectified:
            assert warning == "" and rig.node.input_check.done and not rig.node.input_check.not_rectified
        else:
            assert "does not look rectified" in warning and "rectify: true" in warning
            assert wait_until(lambda: any(status.level == b"\x01" and "does not look rectified" in status.message
                                          for msg in rig.diagnostics for status in msg.status))
    finally:
        rig.close()


def _info_fields(side: str):
    """The rectified calibration of the bundled pair, as image_rect's camera_info would carry it."""
    import types
    info = raw_info(side)
    return types.SimpleNamespace(width=WIDTH, height=HEIGHT, distortion_model="plumb_bob", d=[0.0] * 5,
                                 k=[*info.p[0:3], *info.p[4:7], *info.p[8:11]], r=[1, 0, 0, 0, 1, 0, 0, 0, 1],
                                 p=info.p)
