"""`stereonet_play`: publish a bag's image and camera_info topics over ROS with the recorded timing.

For trying the live node on recorded data where `ros2 bag play` is not installed (pip-only
set-ups). Messages are published from their recorded CDR bytes (no re-encoding), at the bag's
timing scaled by --rate. CompressedImage topics ('.../compressed') are decoded and published as
sensor_msgs/Image on the base topic, since the node takes raw images (turn off with
--keep-compressed). Ends at the end of the bag (or loops with --loop) and on Ctrl-C.
"""

from __future__ import annotations

import argparse
import array
import importlib
import pathlib
import sys
import time

import rclpy
from rclpy.duration import Duration
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image

from stereonet_ros.bag.io import IMAGE_TYPES, INFO_TYPE, BagError, bag_reader
from stereonet_ros.pipeline.messages import ImageConversionError, decode_image
from stereonet_ros.ros.qos import READER_MATCH_MARGIN_S, MatchedWriters

LINGER_S = 0.5  # after the last best-effort sample, before the publishers go


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_play", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=pathlib.Path)
    parser.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                        help="publish topic FROM (as in the bag, after decompression naming) as TO; repeatable")
    parser.add_argument("--topics", nargs="*", help="only these bag topics (default: every Image, "
                                                    "CompressedImage and CameraInfo topic)")
    parser.add_argument("--reliable", action="store_true", help="reliable QoS (default: sensor data, best effort, "
                                                                "as the node subscribes by default)")
    parser.add_argument("--qos-depth", type=int, default=5)
    parser.add_argument("--keep-compressed", action="store_true", help="publish CompressedImage as recorded")
    parser.add_argument("--max-messages", type=int, default=0, help="stop after this many messages (0 = all)")
    parser.add_argument("--wait-for-subscribers", type=float, default=10.0, metavar="SECONDS",
                        help="wait up to this long for a subscriber matched on every topic before starting "
                             "(then plays anyway, saying which topics have none)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.rate <= 0:
        print("stereonet_play: error: --rate must be positive", file=sys.stderr)
        return 2
    remaps = {}
    for item in args.remap:
        if ":=" not in item:
            print(f"stereonet_play: error: --remap expects FROM:=TO, got {item!r}", file=sys.stderr)
            return 2
        source, target = item.split(":=", 1)
        remaps[source] = target
    try:
        with bag_reader(args.bag) as reader:
            return _play(args, reader, remaps)
    except BagError as error:
        print(f"stereonet_play: error: {error}", file=sys.stderr)
        return 1


def _play(args, reader, remaps: dict[str, str]) -> int:
    connections = [c for c in reader.connections if c.msgtype in IMAGE_TYPES + (INFO_TYPE,)
                   and (not args.topics or c.topic in args.topics)]
    if not connections:
        print("stereonet_play: error: no image or camera_info topics to play", file=sys.stderr)
        return 2
    rclpy.init()
    node = rclpy.create_node("stereonet_play")
    try:
        decompress = {c.id: c.msgtype == "sensor_msgs/msg/CompressedImage" and not args.keep_compressed
                      for c in connections}
        writers = MatchedWriters()
        publishers, classes = _publishers(node, args, connections, decompress, remaps, writers)
        _wait_for_readers(node, writers, publishers, args)
        played = 0
        try:
            while True:
                limit = args.max_messages - played if args.max_messages else 0
                played += _play_once(reader, connections, publishers, classes, decompress, args.rate,
                                     deserialize_message, node, limit=limit)
                if not args.loop or (args.max_messages and played >= args.max_messages):
                    break
        except KeyboardInterrupt:
            pass
        _let_the_last_samples_go(publishers.values(), reliable=args.reliable)
        print(f"stereonet_play: published {played} messages", file=sys.stderr)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _wait_for_readers(node, writers: MatchedWriters, publishers: dict, args) -> bool:
    """Wait until every topic, infos included, has a reader that DDS matched with its writer (a
    volatile writer never delivers what it wrote before the match). The reader's own match of
    this writer has no event here: best effort gets a margin for it, reliable repairs what that
    side missed. Returns False on a timeout, having said which topics have no matched reader and
    where the graph shows subscribers that do not match (their QoS), then playing goes on:
    subscribers may come later, as with ros2 bag play."""
    if writers.wait(node, args.wait_for_subscribers):
        if not args.reliable:
            time.sleep(READER_MATCH_MARGIN_S)
        return True
    unmatched = [publisher.topic_name for name, publisher in publishers.items() if not writers.counts[name]]
    seen = [topic for topic in unmatched if node.count_subscribers(topic)]
    offered = "reliable" if args.reliable else "best effort"
    print(f"stereonet_play: warning: no subscriber matched {', '.join(unmatched)} within "
          f"{args.wait_for_subscribers:g} s" + (f"; {', '.join(seen)} has subscribers whose QoS does not match "
                                                f"({offered} offered here: do they ask for reliable? then play "
                                                "with --reliable)" if seen else "") + "; playing anyway",
          file=sys.stderr)
    return False


def _publishers(node, args, connections, decompress: dict, remaps: dict[str, str],
                writers: MatchedWriters) -> tuple[dict, dict]:
    """One publisher per played connection (compressed images decoded to Image unless kept)."""
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=args.qos_depth,
                     reliability=ReliabilityPolicy.RELIABLE if args.reliable else ReliabilityPolicy.BEST_EFFORT)
    publishers, classes = {}, {}
    for connection in connections:
        topic = connection.topic
        if decompress[connection.id]:
            topic = topic[: -len("/compressed")] if topic.endswith("/compressed") else topic + "/decompressed"
        topic = remaps.get(topic, topic)
        classes[connection.id] = _message_class(connection.msgtype)
        kind = Image if decompress[connection.id] else classes[connection.id]
        publishers[connection.id] = node.create_publisher(kind, topic, qos,
                                                          event_callbacks=writers.events(connection.id))
        print(f"stereonet_play: {connection.topic} -> {topic} ({kind.__name__})", file=sys.stderr)
    return publishers, classes


def _let_the_last_samples_go(publishers, *, reliable: bool) -> None:
    """Destroying a publisher drops what its transport has not handed over yet: reliable
    publishers wait until every subscriber has acknowledged; best effort has nothing to wait for,
    so the transport gets a moment (the last pair of a bag would otherwise be lost now and then)."""
    if reliable:
        for publisher in publishers:
            publisher.wait_for_all_acked(Duration(seconds=10))
    else:
        time.sleep(LINGER_S)


def _message_class(msgtype: str):
    """'sensor_msgs/msg/Image' -> the rclpy class (rosidl_runtime_py is not on PyPI)."""
    package, _, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _play_once(reader, connections, publishers, classes, decompress, rate, deserialize_message, node, *,
               limit: int = 0) -> int:
    from sensor_msgs.msg import Image

    count = 0
    wall_start = first = None
    for connection, timestamp, raw in reader.messages(connections=connections):
        if limit and count >= limit:
            break
        if first is None:
            first, wall_start = timestamp, time.monotonic()
        delay = wall_start + (timestamp - first) / 1e9 / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if decompress[connection.id]:
            compressed = reader.deserialize(raw, connection.msgtype)
            try:
                image, order = decode_image(compressed)
            except ImageConversionError as error:
                node.get_logger().error(f"{connection.topic} at {timestamp} ns: {error}", throttle_duration_sec=2.0)
                continue
            msg = Image(height=image.shape[0], width=image.shape[1],
                        encoding=("bgr8" if order == "bgr" else "rgb8") if image.ndim == 3 else
                        ("mono16" if image.dtype.itemsize == 2 else "mono8"),
                        step=image.shape[1] * image.itemsize * (image.shape[2] if image.ndim == 3 else 1))
            msg.header.stamp.sec = int(compressed.header.stamp.sec)
            msg.header.stamp.nanosec = int(compressed.header.stamp.nanosec)
            msg.header.frame_id = compressed.header.frame_id
            msg.data = array.array("B", image.tobytes())
        else:
            msg = deserialize_message(bytes(raw), classes[connection.id])
        publishers[connection.id].publish(msg)
        count += 1
    return count


if __name__ == "__main__":
    sys.exit(main())
