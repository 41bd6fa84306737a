"""`stereonet_node_bench`: the node end to end over loopback DDS, next to the model alone.

Starts `stereonet_node` as its own process (as a user runs it), publishes the bundled sample pair
resized to each size at a fixed rate with fresh stamps, and measures what a subscriber sees:
frames/s and latency (camera stamp -> DisparityImage received, one clock since both run here).
The model-only time is measured in this process on the same frames, so the table's ratio tells
the ROS overhead. With --soak it runs one size for a long time and prints process memory and
latency each minute (the leak check of issue 3; not part of CI).

Both processes use the shipped Fast DDS profile (config/fastdds_large_shm.xml) unless
FASTRTPS_DEFAULT_PROFILES_FILE is already set.
"""

from __future__ import annotations

import argparse
import array
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import threading
import time

import cv2
import numpy as np

from stereonet_ros.checkpoint import resolve_weights, save_checkpoint, shipped_weights_path
from stereonet_ros.model import build_stereonet
from stereonet_ros.node_process import start_node, stop_node
from stereonet_ros.predictor import StereoPredictor
from stereonet_ros.sample import load_sample_pair

PROFILE = pathlib.Path(__file__).resolve().parent.parent / "config" / "fastdds_large_shm.xml"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_node_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x480,960x540", help="comma-separated WxH list")
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--refinement-levels", type=int, default=3)
    parser.add_argument("--weights", default="", help="checkpoint (default: shipped, else random weights: speed "
                                                       "does not depend on their values)")
    parser.add_argument("--precision", default="auto")
    parser.add_argument("--no-compile", action="store_true", help="node and model-only timing without torch.compile")
    parser.add_argument("--rate", type=float, default=15.0, help="publish rate in Hz")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement time per size")
    parser.add_argument("--soak", type=float, default=0.0, metavar="MINUTES",
                        help="soak mode: run the first size this long, report every minute")
    return parser


def _weights(args, workdir: pathlib.Path) -> tuple[str, str]:
    if args.weights:
        return args.weights, args.weights
    if shipped_weights_path(k=args.k, refinement_levels=args.refinement_levels).is_file():
        return str(resolve_weights("", k=args.k, refinement_levels=args.refinement_levels)), "shipped"
    path = save_checkpoint(workdir / "random.pt", build_stereonet(k=args.k, refinement_levels=args.refinement_levels),
                           metadata={"data": "random init, for timing only"})
    return str(path), "random init (timing only)"


def _model_only_ms(weights: str, args, left: np.ndarray, right: np.ndarray, repeats: int = 5) -> float:
    predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision=args.precision,
                                                compile_model=not args.no_compile)
    predictor.predict(left, right)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        predictor.predict(left, right)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def _rss_mb(pid: int) -> float:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(PROFILE))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    workdir = pathlib.Path(tempfile.mkdtemp(prefix="stereonet_bench_"))
    weights, weights_note = _weights(args, workdir)
    sample = load_sample_pair()
    rclpy.init()
    peer = Node("stereonet_bench_peer")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.BEST_EFFORT)
    pubs = {name: peer.create_publisher(kind, name, qos) for name, kind in
            (("left/image_rect", Image), ("right/image_rect", Image),
             ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
    arrivals: list[tuple[int, int]] = []  # (stamp ns, received ns)
    lock = threading.Lock()

    def on_disparity(msg):
        with lock:
            arrivals.append((msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, time.time_ns()))
    peer.create_subscription(DisparityImage, "disparity",
                             on_disparity, QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5,
                                                      reliability=ReliabilityPolicy.RELIABLE))
    executor = SingleThreadedExecutor()
    executor.add_node(peer)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    node = start_node(["-p", f"k:={args.k}", "-p", f"refinement_levels:={args.refinement_levels}",
                       "-p", f"weights:={weights}", "-p", f"precision:={args.precision}", "-p", "device:=cpu",
                       "-p", "status_period:=60.0", "-p", f"compile:={'false' if args.no_compile else 'true'}"],
                      stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rows = []
    try:
        deadline = time.monotonic() + 60
        while not all(p.get_subscription_count() for p in pubs.values()):
            if time.monotonic() > deadline or node.poll() is not None:
                raise RuntimeError("the node did not come up (run stereonet_node by hand to see why)")
            time.sleep(0.1)
        print(f"stereonet_node_bench: K={args.k}, refinement_levels={args.refinement_levels}, {args.precision}"
              f"{'' if args.no_compile else ' compiled'}, "
              f"weights {weights_note}, publishing at {args.rate:g} Hz, Fast DDS profile "
              f"{os.environ['FASTRTPS_DEFAULT_PROFILES_FILE']}", flush=True)
        for width, height in sizes[:1] if args.soak else sizes:
            left = cv2.resize(sample.left, (width, height), interpolation=cv2.INTER_AREA)
            right = cv2.resize(sample.right, (width, height), interpolation=cv2.INTER_AREA)
            model_ms = _model_only_ms(weights, args, left, right)
            messages = _input_messages(left, right, sample, Image, CameraInfo)
            seconds = args.soak * 60 if args.soak else args.seconds
            with lock:
                arrivals.clear()
            # The node compiles on its first frame of a new size: publish until it answers, then measure.
            _publish_until_output(pubs, messages, args.rate, arrivals, lock, timeout=240.0)
            sent = _publish(pubs, messages, args.rate, seconds + 3.0, soak_report=(node.pid, arrivals, lock)
                            if args.soak else None)
            time.sleep(2.0)
            with lock:
                # Skip the first 3 s after the first output: warm-up (compilation, allocation, kernel
                # selection) is not steady state.
                first = arrivals[0][1] if arrivals else 0
                steady = [a for a in arrivals if a[1] >= first + 3_000_000_000]
            rows.append(_row(width, height, steady, seconds, model_ms, len(sent)))
    finally:
        stop_node(node)
        executor.shutdown()
        peer.destroy_node()
        rclpy.try_shutdown()
    print(f"{'size':>9} | {'model-only ms':>13} | {'node fps':>8} | {'latency ms (median)':>19} | "
          f"{'p90 ms':>7} | {'received/sent':>13}")
    for row in rows:
        print(f"{row['size']:>9} | {row['model_ms']:13.0f} | {row['fps']:8.2f} | {row['latency_ms']:19.0f} | "
              f"{row['p90_ms']:7.0f} | {row['received']:>6}/{row['sent']:<6}")
    return 0


def _input_messages(left, right, sample, Image, CameraInfo):
    height, width = left.shape
    scale = width / sample.left.shape[1]
    fx, cy = sample.fx * scale, sample.cy * scale
    result = {}
    for side, image, cx in (("left", left, sample.cx_left * scale), ("right", right, sample.cx_right * scale)):
        msg = Image(height=height, width=width, encoding="mono8", step=width)
        msg.header.frame_id = "bench_left_optical"
        msg.data = array.array("B", image.tobytes())
        info = CameraInfo(width=width, height=height, distortion_model="plumb_bob")
        info.header.frame_id = "bench_left_optical"
        info.d = [0.0] * 5
        info.k = [fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        tx = 0.0 if side == "left" else -fx * sample.baseline
        info.p = [fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        result[side] = (msg, info)
    return result


def _publish_until_output(pubs, messages, rate, arrivals, lock, *, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        _publish(pubs, messages, rate, 1.0)
        with lock:
            if arrivals:
                arrivals.clear()
                return
    raise RuntimeError("the node produced no disparity (compilation or start-up failed?)")


def _publish(pubs, messages, rate, seconds, *, soak_report=None):
    sent = []
    period = 1.0 / rate
    start = time.monotonic()
    next_report = start + 60.0
    while time.monotonic() - start < seconds:
        stamp = time.time_ns()
        for side in ("left", "right"):
            image, info = messages[side]
            for msg in (image, info):
                msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            pubs[f"{side}/camera_info"].publish(info)
            pubs[f"{side}/image_rect"].publish(image)
        sent.append(stamp)
        if soak_report and time.monotonic() >= next_report:
            pid, arrivals, lock = soak_report
            with lock:
                recent = [(r - s) / 1e6 for s, r in arrivals if s >= stamp - 60_000_000_000]
            print(f"[soak] minute {len(sent) * period / 60:5.1f}: node RSS {_rss_mb(pid):7.1f} MB, latency median "
                  f"{statistics.median(recent) if recent else float('nan'):6.0f} ms over {len(recent)} frames",
                  flush=True)
            next_report += 60.0
        time.sleep(max(0.0, start + len(sent) * period - time.monotonic()))
    return sent


def _row(width, height, arrivals, seconds, model_ms, sent):
    latencies = sorted((received - stamp) / 1e6 for stamp, received in arrivals)
    span = (arrivals[-1][1] - arrivals[0][1]) / 1e9 if len(arrivals) > 1 else 0.0
    return {"size": f"{width}x{height}", "model_ms": model_ms,
            "fps": (len(arrivals) - 1) / span if span > 0 else 0.0,
            "latency_ms": statistics.median(latencies) if latencies else float("nan"),
            "p90_ms": latencies[int(0.9 * (len(latencies) - 1))] if latencies else float("nan"),
            "received": len(arrivals), "sent": sent}


if __name__ == "__main__":
    sys.exit(main())
