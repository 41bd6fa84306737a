"""`stereonet_bench dds`: how many large best-effort images reach a subscriber in another process,
with Fast DDS's default transports and with the shipped large shared-memory profile.

A publisher process sends --count images of --size (32FC1, the node's disparity and depth format:
3.7 MB at 1280x720) at --rate to a best-effort subscriber process (sensor-data QoS, as viewers
and the node use), once per configuration, and prints received/sent for each. This is a
measurement, not a test: loss depends on the machine's load and its shared-memory limits.
"""

from __future__ import annotations

import argparse
import os
import select
import subprocess
import sys
import textwrap

from stereonet_ros.pipeline.resources import fastdds_profile

SUBSCRIBER = textwrap.dedent("""
    import sys, time, rclpy
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data, QoSProfile
    from sensor_msgs.msg import Image
    qos = QoSProfile(depth=10) if sys.argv[3] == "reliable" else qos_profile_sensor_data
    rclpy.init(); node = Node("dds_bench_sub"); got = []
    node.create_subscription(Image, "dds_bench_image", lambda m: got.append(len(m.data)), qos)
    print("ready", flush=True)
    end = time.time() + float(sys.argv[1])
    while time.time() < end and len(got) < int(sys.argv[2]):
        rclpy.spin_once(node, timeout_sec=0.05)
    print("received", len(got), flush=True)
""")
PUBLISHER = textwrap.dedent("""
    import array, sys, time, rclpy, rclpy.duration
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data, QoSProfile
    from sensor_msgs.msg import Image
    width, height, count, rate = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    qos = QoSProfile(depth=10) if sys.argv[5] == "reliable" else qos_profile_sensor_data
    rclpy.init(); node = Node("dds_bench_pub")
    from stereonet_ros.ros.qos import MatchedWriters
    writers = MatchedWriters()
    pub = node.create_publisher(Image, "dds_bench_image", qos, event_callbacks=writers.events("image"))
    writers.wait(node, 20.0)
    time.sleep(0.5)  # the reader matches this writer at about the same time
    msg = Image(height=height, width=width, encoding="32FC1", step=width * 4)
    msg.data = array.array("B", bytes(height * width * 4))
    for _ in range(count):
        pub.publish(msg)
        time.sleep(1.0 / rate)
    if sys.argv[5] == "reliable":  # stay until every sample is acknowledged
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=30))
""")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench dds", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", default="1280x720", help="WxH of the 32FC1 images")
    parser.add_argument("--count", type=int, default=50)
    parser.add_argument("--rate", type=float, default=10.0, help="images per second")
    return parser


def deliver(width: int, height: int, count: int, rate: float, *, profile: str | None, reliable: bool = False) -> int:
    """Images received of ``count`` sent between two processes; ``profile`` None = Fast DDS
    defaults; best effort (sensor-data QoS) unless ``reliable``."""
    qos = "reliable" if reliable else "best_effort"
    env = {key: value for key, value in os.environ.items() if key != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = profile
    listen_s = count / rate + 15
    subscriber = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(listen_s), str(count), qos], env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        # Bounded: a subscriber that never starts must fail the measurement, not hang it.
        started = select.select([subscriber.stdout], [], [], 60.0)[0]
        if not started or subscriber.stdout.readline().strip() != "ready":
            raise RuntimeError("the subscriber did not start within 60 s")
        subprocess.run([sys.executable, "-c", PUBLISHER, str(width), str(height), str(count), str(rate), qos],
                       env=env, check=True, capture_output=True, text=True, timeout=listen_s + 30)
        output, _ = subscriber.communicate(timeout=listen_s + 30)
    finally:
        if subscriber.poll() is None:
            subscriber.kill()
    return int(output.strip().split()[-1])


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    width, height = (int(v) for v in args.size.split("x"))
    print(f"stereonet_bench dds: {args.count} best-effort 32FC1 images of {width}x{height} "
          f"({width * height * 4 / 1e6:.1f} MB) at {args.rate:g} Hz between two processes")
    for name, profile in (("Fast DDS defaults", None), ("shipped profile", str(fastdds_profile()))):
        received = deliver(width, height, args.count, args.rate, profile=profile)
        print(f"{name:18}: {received:4d}/{args.count} received ({100 * received / args.count:.0f} %)", flush=True)
    return 0

