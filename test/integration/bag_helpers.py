"""Bags as recorders leave them, written with rosbags for the replay and fleet tests: a rosbag2
folder named as `ros2 bag record -o NAME` names it, a recording with no message, a pair of
cameras whose stamps never meet. (Imported by the tests beside it: pytest puts this folder on
sys.path, as test/conftest.py does for ros_helpers)."""

from __future__ import annotations

import pathlib

from stereonet_ros.bag.io import MessageFactory, bag_reader, bag_writer
from stereonet_ros.bag.sample_bag import write_bag


def write_recording(path: pathlib.Path, pairs, calibration: dict, **kwargs) -> pathlib.Path:
    """A bag laid out as `ros2 bag record -o PATH` lays it out, whatever PATH's name (run.bag
    included): PATH/metadata.yaml beside PATH/<name>_0.mcap (or .db3). rosbags' Writer names its
    file after the folder it writes, so the bag is written as <name>_0 and the folder renamed."""
    staging = path.with_name(path.name + "_0")
    write_bag(staging, pairs, calibration, **kwargs)
    staging.rename(path)
    return path


def rewrite_bag(source: pathlib.Path, target: pathlib.Path, change, storage: str = "mcap") -> pathlib.Path:
    """A copy of ``source`` with every message passed through ``change(connection, bag_time_ns,
    message) -> (bag_time_ns, message)`` (deserialised with the bag's types, serialised again)."""
    factory = MessageFactory()
    with bag_reader(source) as reader, bag_writer(target, storage) as writer:
        copies = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, rihs01=c.digest,
                                              serialization_format="cdr") for c in reader.connections}
        for connection, timestamp, raw in reader.messages():
            timestamp, msg = change(connection, timestamp, reader.deserialize(raw, connection.msgtype))
            writer.write(copies[connection.id], timestamp, factory.serialize(msg))
    return target


def right_camera_late(source: pathlib.Path, target: pathlib.Path, late_ns: int) -> pathlib.Path:
    """A copy of a stereo bag whose right camera (image and camera_info) stamps every frame
    ``late_ns`` after the left: two unsynchronised cameras."""
    factory = MessageFactory()

    def shift(connection, timestamp: int, msg):
        if "/right/" not in connection.topic:
            return timestamp, msg
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec + late_ns
        return timestamp + late_ns, factory.with_header(msg, factory.header(stamp, msg.header.frame_id))

    return rewrite_bag(source, target, shift)


def write_empty_recording(path: pathlib.Path, pairs, calibration: dict, **kwargs) -> pathlib.Path:
    """A recording started and stopped at once: the four stereo topics, no message on any."""
    return write_recording(path, pairs, calibration, frames=0, **kwargs)
