"""The node's output side: its publishers, what one frame publishes on them, and the diagnostics
message. Messages are built by the factory the replay also uses (pipeline/message_factory.py),
here over rclpy's classes."""

from __future__ import annotations

import array
from typing import Any

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header, String
from stereo_msgs.msg import DisparityImage

from stereonet_ros.pipeline.message_factory import MessageFactory
from stereonet_ros.pipeline.messages import depth_image_fields, float_image_fields, image_fields

# rclpy's message classes under the names the factory asks for; array.array skips rclpy's
# per-element check of a uint8[] field.
ROS_MESSAGES = MessageFactory({
    "builtin_interfaces/msg/Time": Time, "std_msgs/msg/Header": Header, "sensor_msgs/msg/Image": Image,
    "sensor_msgs/msg/CompressedImage": CompressedImage, "sensor_msgs/msg/CameraInfo": CameraInfo,
    "sensor_msgs/msg/PointCloud2": PointCloud2, "sensor_msgs/msg/PointField": PointField,
    "sensor_msgs/msg/RegionOfInterest": RegionOfInterest, "stereo_msgs/msg/DisparityImage": DisparityImage,
}, byte_array=lambda data: array.array("B", data))


class Outputs:
    """The output publishers (the frames' and the reports') and what one frame publishes. The
    frames' are reliable: a reliable publisher serves reliable and best-effort subscribers."""

    def __init__(self, node: Node, *, params: dict[str, Any]) -> None:
        self._params = params  # the node's, read per frame: publish_* and depth_encoding change at run time
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=params["qos_depth"],
                         reliability=ReliabilityPolicy.RELIABLE)
        self.disparity = node.create_publisher(DisparityImage, "disparity", qos)
        self.depth = node.create_publisher(Image, "depth/image", qos)
        self.depth_info = node.create_publisher(CameraInfo, "depth/camera_info", qos)
        self.confidence = node.create_publisher(Image, "confidence", qos)
        self.points = node.create_publisher(PointCloud2, "points2", qos)
        # With rectify, the rectified views for viewers to overlay (image_proc's names).
        self.rectified = ({side: node.create_publisher(Image, f"{side}/image_rect", qos)
                           for side in ("left", "right")} if params["rectify"] else {})
        # The node's reports: ~/status (JSON) and, absolute as diagnostic_updater publishes it,
        # /diagnostics, where aggregators and rqt_robot_monitor listen.
        self.status = node.create_publisher(String, "~/status", 10)
        self.diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def wanted(self, prepared) -> dict[str, bool]:
        """Which outputs to compute: switched on, and somebody subscribes (depth and points also
        need usable calibration)."""
        p, calibrated = self._params, prepared.geometry is not None
        return {
            "disparity": p["publish_disparity"] and self.disparity.get_subscription_count() > 0,
            "depth": (p["publish_depth"] and calibrated
                      and (self.depth.get_subscription_count() > 0 or self.depth_info.get_subscription_count() > 0)),
            "confidence": p["publish_confidence"] and self.confidence.get_subscription_count() > 0,
            "points": p["publish_points"] and calibrated and self.points.get_subscription_count() > 0,
        }

    def publish_rectified(self, header, prepared) -> None:
        if not (self.rectified and self._params["publish_rectified"]):
            return
        for side, view in (("left", prepared.left), ("right", prepared.right)):
            if self.rectified[side].get_subscription_count():
                self.rectified[side].publish(ROS_MESSAGES.image(header, image_fields(view, prepared.color_order)))

    def publish(self, header, prepared, outputs, wanted: dict[str, bool]) -> None:
        """One frame's ``outputs`` (pipeline/frame.py's FrameOutputs) under the left image's ``header``."""
        if wanted["disparity"]:
            self.disparity.publish(ROS_MESSAGES.disparity(header, outputs.disparity))
        if wanted["depth"]:
            self.depth.publish(ROS_MESSAGES.image(header, depth_image_fields(outputs.depth,
                                                                             self._params["depth_encoding"])))
            self.depth_info.publish(ROS_MESSAGES.depth_camera_info(header, prepared))
        if wanted["confidence"]:
            self.confidence.publish(ROS_MESSAGES.image(header, float_image_fields(outputs.confidence)))
        if wanted["points"] and outputs.points is not None:
            self.points.publish(ROS_MESSAGES.point_cloud(header, outputs.points))


def diagnostics_msg(report, *, name: str, hardware_id: str, stamp) -> DiagnosticArray:
    """pipeline/health.py's HealthReport as the one DiagnosticStatus of a DiagnosticArray."""
    status = DiagnosticStatus(level=bytes([report.level]), message=report.message, name=name, hardware_id=hardware_id,
                              values=[KeyValue(key=key, value=value) for key, value in report.values.items()])
    array_msg = DiagnosticArray(status=[status])
    array_msg.header.stamp = stamp
    return array_msg
