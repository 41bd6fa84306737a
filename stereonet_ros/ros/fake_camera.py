"""`stereonet_fake_camera`: a stand-in for a stereo camera driver.

It publishes as one does (camera_info for both sides, then the left and the right image back to
back, all stamped alike) at a fixed rate, with the QoS it is given and the Fast DDS settings of its
own process, and prints how many pairs it sent. Run it as its own process beside the node to see
what arrives (the delivery bench and tests do):

    stereonet_fake_camera --size 640x480 --count 30 --rate 2 --reliability reliable
    stereonet_fake_camera --frames ../shared/data/adapt/drivingstereo --count 2400 --rate 2

Without --frames it sends one pair of random pixels over and over; with it, the real pairs of a
folder (one folder per frame holding left.* and right.*), in order, looped, at their own size.
"""

from __future__ import annotations

import argparse
import array
import pathlib
import sys
import time

import numpy as np
import rclpy
import rclpy.duration
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image

from stereonet_ros.data.readers import read_frame_folders
from stereonet_ros.ros.client import camera_info_message
from stereonet_ros.ros.qos import READER_MATCH_MARGIN_S, MatchedWriters


def add_stream_options(parser: argparse.ArgumentParser, *, sizes: str | None = None) -> None:
    """The stream's shape: image size, pair count and rate (also the delivery bench's options,
    which runs this camera; ``sizes``: its default comma-separated list, for --sizes)."""
    if sizes is None:
        parser.add_argument("--size", default="640x480", help="WxH of the rgb8 images")
    else:
        parser.add_argument("--sizes", default=sizes, help="comma-separated WxH of rgb8 images")
    parser.add_argument("--count", type=int, default=30, help="pairs to send" + (" per run" if sizes else ""))
    parser.add_argument("--rate", type=float, default=2.0, help="pairs per second")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_fake_camera", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_stream_options(parser)
    parser.add_argument("--reliability", choices=("reliable", "best_effort"), default="reliable")
    parser.add_argument("--frames", type=pathlib.Path,
                        help="send these real pairs, looped (one folder per frame with left.* and right.*)")
    parser.add_argument("--fx", type=float, default=500.0, help="focal length in px of the CameraInfo sent")
    parser.add_argument("--baseline", type=float, default=0.1, help="baseline in m of the CameraInfo sent")
    parser.add_argument("--wait-subscribers", type=float, default=20.0,
                        help="seconds to wait for a subscriber on every topic before sending")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    pairs = _pairs(args)
    if not pairs:
        print(f"stereonet_fake_camera: no pairs under {args.frames}", file=sys.stderr)
        return 2
    reliability = ReliabilityPolicy.RELIABLE if args.reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    # A driver's usual QoS: keep last, a short history.
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=reliability)
    rclpy.init()
    node = rclpy.create_node("fake_stereo_driver")
    writers = MatchedWriters()
    publishers = {name: node.create_publisher(kind, name, qos, event_callbacks=writers.events(name))
                  for name, kind in (("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo),
                                     ("left/image_rect", Image), ("right/image_rect", Image))}
    if not writers.wait(node, args.wait_subscribers):
        print(f"stereonet_fake_camera: no subscriber matched on every input topic after {args.wait_subscribers:g} s",
              file=sys.stderr, flush=True)
        return 1
    time.sleep(READER_MATCH_MARGIN_S)
    _send(publishers, pairs, args)
    if reliability == ReliabilityPolicy.RELIABLE:  # stay until every sample is acknowledged
        for publisher in publishers.values():
            publisher.wait_for_all_acked(rclpy.duration.Duration(seconds=20))
    else:
        time.sleep(1.0)  # let the last best-effort samples go before the process ends
    print(f"sent {args.count}", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


def _pairs(args) -> list[tuple[np.ndarray, np.ndarray]]:
    """The (left, right) views to send: --frames' pairs in order, else one random --size pair."""
    if args.frames is not None:
        return [(sample.left, sample.right) for sample in (found.load() for found in read_frame_folders(args.frames))]
    width, height = (int(v) for v in args.size.split("x"))
    rng = np.random.default_rng(0)
    return [tuple(rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for _ in ("left", "right"))]


def _send(publishers: dict, pairs: list, args) -> None:
    """--count pairs at --rate with fresh stamps, looping over ``pairs``; camera_info first, then
    left and right, as a stereo driver does."""
    views = [{side: (image.shape, image.tobytes()) for side, image in zip(("left", "right"), pair)} for pair in pairs]
    start_ns = time.time_ns()
    for index in range(args.count):
        stamp = start_ns + int(index * 1e9 / args.rate)
        frame = views[index % len(views)]
        height, width = frame["left"][0][:2]
        for side, cx in (("left", width / 2), ("right", width / 2 - 4)):
            publishers[f"{side}/camera_info"].publish(camera_info_message(
                stamp, "left_optical", width=width, height=height, fx=args.fx, cx=cx, cy=height / 2,
                tx=0.0 if side == "left" else -args.fx * args.baseline))
        for side in ("left", "right"):
            msg = Image(height=height, width=width, encoding="rgb8", step=width * 3,
                        data=array.array("B", frame[side][1]))
            msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            msg.header.frame_id = "left_optical"
            publishers[f"{side}/image_rect"].publish(msg)
        time.sleep(max(0.0, start_ns / 1e9 + (index + 1) / args.rate - time.time()))

if __name__ == "__main__":
    sys.exit(main())
