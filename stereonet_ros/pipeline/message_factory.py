"""One way to build the output messages from the shared field values (pipeline/messages.py),
for whichever message classes a caller has: the node's rclpy classes (ros/outputs.py) and the
replay's rosbags classes (bag/io.py). The two libraries differ in their classes and in how a
message holds a primitive array, but share the field names, which is all this code uses."""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from stereonet_ros.pipeline.messages import (
    POINT_FIELDS,
    POINTFIELD_FLOAT32,
    DisparityFields,
    ImageFields,
    PointCloudFields,
    rectified_camera_info_fields,
)

INFO_TYPE = "sensor_msgs/msg/CameraInfo"


class MessageFactory:
    """Messages of ``types`` (ROS type name, e.g. "sensor_msgs/msg/Image" -> class) from field values.

    byte_array(data: bytes) gives a uint8[] field's value as the library holds it (rclpy:
    array.array, which skips its per-element check; rosbags: a numpy view). float64 arrays are
    numpy arrays, which both take."""

    def __init__(self, types: Mapping[str, type], *, byte_array: Callable[[bytes], Any]) -> None:
        self.types, self._bytes = types, byte_array

    def header(self, stamp_ns: int, frame_id: str):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)

    def image(self, header, fields: ImageFields):
        return self.types["sensor_msgs/msg/Image"](header=header, height=fields.height, width=fields.width,
                                                    encoding=fields.encoding, is_bigendian=fields.is_bigendian,
                                                    step=fields.step, data=self._bytes(fields.data))

    def compressed_image(self, header, encoded: bytes, fmt: str):
        return self.types["sensor_msgs/msg/CompressedImage"](header=header, format=fmt, data=self._bytes(encoded))

    def point_cloud(self, header, fields: PointCloudFields):
        point_field = self.types["sensor_msgs/msg/PointField"]
        return self.types["sensor_msgs/msg/PointCloud2"](
            header=header, height=fields.height, width=fields.width,
            fields=[point_field(name=name, offset=offset, datatype=POINTFIELD_FLOAT32, count=1)
                    for name, offset in POINT_FIELDS],
            is_bigendian=fields.is_bigendian, point_step=fields.point_step, row_step=fields.row_step,
            data=self._bytes(fields.data), is_dense=fields.is_dense)

    def disparity(self, header, fields: DisparityFields):
        x, y, width, height = fields.valid_window
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](x_offset=x, y_offset=y, width=width, height=height,
                                                              do_rectify=False)
        return self.types["stereo_msgs/msg/DisparityImage"](
            header=header, image=self.image(header, fields.image), f=float(fields.f), t=float(fields.t),
            valid_window=roi, min_disparity=float(fields.min_disparity), max_disparity=float(fields.max_disparity),
            delta_d=float(fields.delta_d))

    def camera_info(self, header, **geometry):
        """A rectified CameraInfo; ``geometry`` as for rectified_camera_info_fields."""
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, width=0, height=0,
                                                              do_rectify=False)
        return self.types[INFO_TYPE](header=header, binning_x=0, binning_y=0, roi=roi,
                                     **rectified_camera_info_fields(**geometry))

    def depth_camera_info(self, header, prepared):
        """The depth image's CameraInfo: the left view's under ``header``; where the pair was
        rectified here (``prepared.rectified_infos``), in the rectified frame without distortion,
        as the depth is (pipeline/frame.py's PreparedFrame)."""
        info = prepared.frame.left_info
        if prepared.rectified_infos is None:
            return self.with_header(info, header)
        rectified = prepared.rectified_infos[0]
        return self.with_header(info, header, d=np.zeros(0), k=np.asarray(rectified.k, dtype=np.float64),
                                r=np.asarray(rectified.r, dtype=np.float64))

    def with_header(self, msg, header, **fields):
        """A copy of ``msg`` (shallow: what it shares is replaced or never written) under ``header``."""
        copied = copy.copy(msg)
        for name, value in {"header": header, **fields}.items():
            setattr(copied, name, value)
        return copied
