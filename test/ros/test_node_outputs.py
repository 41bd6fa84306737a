"""One message factory (pipeline/message_factory.py) for the node's rclpy classes and the replay's
rosbags classes: each output message built by both is the same message once the rosbags one has
gone through CDR into rclpy's class (what a subscriber of a replayed bag gets)."""

from __future__ import annotations

import types

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

from stereonet_ros.bag.io import MessageFactory
from stereonet_ros.core.geometry import StereoGeometry
from stereonet_ros.pipeline.messages import disparity_fields, float_image_fields, point_cloud_fields
from stereonet_ros.ros.node_outputs import ROS_MESSAGES

BAG = MessageFactory()
STAMP_NS = 12_500_000_001
GEOMETRY = {"width": 4, "height": 3, "fx": 400.0, "cx": 2.0, "cy": 1.5, "tx": -48.0}


def built(make):
    """(the rclpy message, the rosbags one) as a subscriber gets them: through CDR into rclpy's
    class (float32 fields rounded alike); ``make(factory, header)`` builds one."""
    ours = make(ROS_MESSAGES, ROS_MESSAGES.header(STAMP_NS, "left_optical"))
    theirs = make(BAG, BAG.header(STAMP_NS, "left_optical"))
    return (deserialize_message(serialize_message(ours), type(ours)),
            deserialize_message(bytes(BAG.serialize(theirs)), type(ours)))


def test_an_image_a_cloud_and_a_camera_info_are_the_same_from_both_factories():
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    image, image_back = built(lambda factory, header: factory.image(header, float_image_fields(depth)))
    assert isinstance(image, Image) and image == image_back
    np.testing.assert_array_equal(np.frombuffer(image.data, np.float32).reshape(3, 4), depth)
    assert (image.header.stamp.sec, image.header.stamp.nanosec) == (12, 500_000_001)

    points = np.random.default_rng(0).normal(size=(3, 4, 3)).astype(np.float32)
    colour = np.full((3, 4), 200, np.uint8)
    cloud, cloud_back = built(lambda factory, header: factory.point_cloud(header,
                                                                          point_cloud_fields(points, colour, "rgb")))
    assert isinstance(cloud, PointCloud2) and cloud == cloud_back
    assert [(f.name, f.offset) for f in cloud.fields] == [("x", 0), ("y", 4), ("z", 8), ("rgb", 12)]

    info, info_back = built(lambda factory, header: factory.camera_info(header, **GEOMETRY))
    assert isinstance(info, CameraInfo) and info == info_back
    assert list(info.p) == [400.0, 0.0, 2.0, -48.0, 0.0, 400.0, 1.5, 0.0, 0.0, 0.0, 1.0, 0.0]


def test_a_disparity_image_is_the_same_from_both_factories():
    geometry = StereoGeometry(fx=400.0, baseline=0.12)
    fields = disparity_fields(np.full((3, 4), 7.5, np.float32), geometry=geometry, max_search=63.0, delta_d=0.25)
    disparity, back = built(lambda factory, header: factory.disparity(header, fields))
    assert isinstance(disparity, DisparityImage) and disparity == back
    assert (disparity.f, disparity.t, disparity.delta_d) == (400.0, pytest.approx(0.12), 0.25)
    assert disparity.image.header == disparity.header


@pytest.mark.parametrize("rectified_here", [False, True])
def test_the_depth_camera_info_is_the_left_views_or_its_rectified_one(rectified_here):
    """Without rectification here the depth's CameraInfo is the left view's, restamped; with it,
    the rectified K and R without distortion (the depth is in the rectified frame), P kept."""
    rectified = types.SimpleNamespace(k=tuple(np.arange(9.0)), r=tuple(np.eye(3).ravel()))

    def make(factory, header):
        left = factory.camera_info(factory.header(1, "left_optical"), **GEOMETRY)
        left.d = np.array([0.1, -0.2, 0.0, 0.0, 0.01])
        prepared = types.SimpleNamespace(frame=types.SimpleNamespace(left_info=left),
                                         rectified_infos=(rectified, rectified) if rectified_here else None)
        return factory.depth_camera_info(header, prepared)
    info, back = built(make)
    assert info == back
    assert (info.header.stamp.sec, info.header.stamp.nanosec) == (12, 500_000_001)
    if rectified_here:
        assert (list(info.d), list(info.k), list(info.r)) == ([], list(rectified.k), list(rectified.r))
    else:
        assert list(info.d) == [0.1, -0.2, 0.0, 0.0, 0.01] and list(info.k) == [400, 0, 2, 0, 400, 1.5, 0, 0, 1]
    assert list(info.p)[3] == -48.0
