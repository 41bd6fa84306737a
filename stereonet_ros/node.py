"""`stereonet_node`: the ROS 2 node (rectified pair + CameraInfo in, disparity and depth out)."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    return argparse.ArgumentParser(
        prog="stereonet_node",
        description="StereoNet disparity/depth node. Configure it with ROS parameters: "
                    "ros2 run stereonet_ros stereonet_node --ros-args --params-file config/stereonet.yaml",
        epilog="Topics: left/image_rect, right/image_rect, left/camera_info, right/camera_info in; "
               "disparity, depth/image, depth/camera_info, confidence out.")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ros_args_at = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    build_parser().parse_args(argv[:ros_args_at])
    print("stereonet_node: the ROS node is not wired yet", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
