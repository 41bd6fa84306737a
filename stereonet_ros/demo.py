"""`stereonet_demo`: the main job on built-in defaults, end to end.

1. Starts `stereonet_node` (own process) with config/stereonet.yaml and the shipped weights.
2. Plays the bundled sample bag (six OAK-D Lite pairs, MIT) into it with `stereonet_play`,
   discovery on loopback, at a rate the model can follow on this machine.
3. Records what the node publishes (disparity, depth, confidence) into a rosbag2 and writes
   colourised disparity PNGs; prints frames/s and latency.
4. Processes the same bag offline with `stereonet_replay` and checks that the offline
   disparities equal the live ones.

--pair-only skips ROS and runs the model once on the bundled pair (the quickest check).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import threading
import time

import cv2
import numpy as np
import torch

from stereonet_ros.bag import open_reader
from stereonet_ros.camera import StereoGeometry
from stereonet_ros.checkpoint import CheckpointError, resolve_weights, save_checkpoint
from stereonet_ros.model import build_stereonet
from stereonet_ros.node_process import start_node, stop_node
from stereonet_ros.parameters import load_params_file
from stereonet_ros.predictor import StereoPredictor
from stereonet_ros.sample import SAMPLE_DIR, load_sample_pair
from stereonet_ros.visualize import colorize_confidence, colorize_disparity, side_by_side

PACKAGE_DIR = pathlib.Path(__file__).resolve().parent
SAMPLE_BAG = SAMPLE_DIR / "sample_bag"
NAMESPACE = "/stereo"


def default_params_file() -> pathlib.Path:
    """config/stereonet.yaml: from the source tree, else the installed share/ folder."""
    source = PACKAGE_DIR.parent / "config" / "stereonet.yaml"
    if source.is_file():
        return source
    prefix = pathlib.Path(sys.prefix)
    return prefix / "share" / "stereonet_ros" / "config" / "stereonet.yaml"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--output", type=pathlib.Path, default=pathlib.Path("demo_output"),
                        help="folder for bags and PNGs (default: ./demo_output, replaced)")
    parser.add_argument("--params-file", type=pathlib.Path, default=None,
                        help="node parameters (default: the package's config/stereonet.yaml)")
    parser.add_argument("--weights", default="", help="checkpoint (default: the YAML's, i.e. the shipped weights)")
    parser.add_argument("--bag", type=pathlib.Path, default=SAMPLE_BAG, help="input bag (default: the bundled one)")
    parser.add_argument("--pair-only", action="store_true", help="no ROS: run the model once on the bundled pair")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    params_file = args.params_file or default_params_file()
    try:
        params = load_params_file(params_file)
    except ValueError as error:
        print(f"stereonet_demo: error: {error}", file=sys.stderr)
        return 2
    if args.weights:
        params["weights"] = args.weights
    args.output.mkdir(parents=True, exist_ok=True)
    weights, trained = _weights(params, args.output)
    if weights is None:
        return 2
    params["weights"] = str(weights)
    predictor = StereoPredictor.from_checkpoint(weights, max_disparity=params["max_disparity"],
                                                device=params["device"], precision=params["precision"],
                                                compile_model=params["compile"])
    model_ms = _single_pair(predictor, args.output, trained)
    if args.pair_only:
        return 0
    return _live_and_offline(args, params_file, params, model_ms, predictor)


def _weights(params, output: pathlib.Path) -> tuple[pathlib.Path | None, bool]:
    try:
        return resolve_weights(params["weights"], k=params["k"], refinement_levels=params["refinement_levels"]), True
    except CheckpointError as error:
        if params["weights"]:
            print(f"stereonet_demo: error: {error}", file=sys.stderr)
            return None, False
        # No shipped weights for this variant yet: show the pipeline end to end anyway, loudly.
        print(f"WARNING: {error}\nWARNING: using an UNTRAINED network (seed 0): the pictures show the pipeline, "
              "not depth quality.", file=sys.stderr)
        torch.manual_seed(0)
        model = build_stereonet(k=params["k"], refinement_levels=params["refinement_levels"],
                                max_disparity=params["max_disparity"])
        return save_checkpoint(output / "untrained_weights.pt", model, metadata={"data": "untrained, seed 0"}), False


def _single_pair(predictor: StereoPredictor, output: pathlib.Path, trained: bool) -> float:
    sample = load_sample_pair()
    predictor.predict(sample.left, sample.right)  # warm-up: first call pays allocation and kernel choice
    start = time.perf_counter()
    prediction = predictor.predict(sample.left, sample.right)
    elapsed = time.perf_counter() - start
    geometry = StereoGeometry(fx=sample.fx, baseline=sample.baseline, cx_offset=sample.cx_left - sample.cx_right)
    depth = geometry.disparity_to_depth(prediction.disparity - geometry.cx_offset)
    out = output / f"{sample.name}_{predictor.config.variant_name}.png"
    cv2.imwrite(str(out), side_by_side(sample.left, colorize_disparity(prediction.disparity),
                                       colorize_confidence(prediction.confidence)))
    height, width = sample.left.shape
    finite = np.isfinite(depth)
    print(predictor.describe())
    print(f"weights: {'trained' if trained else 'UNTRAINED (no shipped checkpoint for this variant)'}")
    print(f"[pair] bundled OAK-D Lite pair '{sample.name}', {width}x{height}: model {elapsed * 1000:.0f} ms; "
          f"disparity median {np.median(prediction.disparity):.2f} px; depth median "
          f"{np.median(depth[finite]) if finite.any() else float('nan'):.2f} m; wrote {out}")
    return elapsed * 1000


def _live_and_offline(args, params_file, params, model_ms: float, predictor) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="stereonet_demo_log_"))
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(params_file.parent / "fastdds_large_shm.xml"))
    if not pathlib.Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]).is_file():
        del os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"]
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CameraInfo, Image
    from stereo_msgs.msg import DisparityImage

    from stereonet_ros.bag import open_writer
    from stereonet_ros.messages import stamp_to_ns

    with contextlib.closing(open_reader(args.bag)) as reader:
        left_images = [c for c in reader.connections if "left/image_rect" in c.topic]
        frames = left_images[0].msgcount if left_images else 0
        period_s = reader.duration / 1e9 / max(frames - 1, 1)
    # Play slowly enough that the model sees every pair: one frame per ~3 model times (the node
    # runs in another process beside the player and the recorder).
    rate = min(1.0, period_s / (3.0 * model_ms / 1000)) if period_s > 0 else 1.0
    live_bag = args.output / "live_output_bag"
    offline_bag = args.output / "offline_output_bag"
    for path in (live_bag, offline_bag):
        shutil.rmtree(path, ignore_errors=True)

    rclpy.init()
    recorder = rclpy.create_node("stereonet_demo_recorder")
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
    writer = open_writer(live_bag, "mcap")
    lock = threading.Lock()
    recording = threading.Event()  # off during the warm-up frame
    warm_outputs: list = []
    received: dict[str, list] = {}
    arrival_s: list[float] = []
    topics = {"disparity": (DisparityImage, "stereo_msgs/msg/DisparityImage"),
              "depth/image": (Image, "sensor_msgs/msg/Image"),
              "depth/camera_info": (CameraInfo, "sensor_msgs/msg/CameraInfo"),
              "confidence": (Image, "sensor_msgs/msg/Image")}
    from stereonet_ros.bag import jazzy_typestore
    typestore = jazzy_typestore()
    connections = {name: writer.add_connection(f"{NAMESPACE}/{name}", msgtype, typestore=typestore)
                   for name, (_, msgtype) in topics.items()}

    def record(name):
        def callback(msg):
            with lock:
                if not recording.is_set():
                    warm_outputs.append(name)
                    return
                writer.write(connections[name], stamp_to_ns(msg.header.stamp), serialize_message(msg))
                received.setdefault(name, []).append(msg)
                if name == "disparity":
                    arrival_s.append(time.monotonic())
        return callback
    for name, (kind, _) in topics.items():
        recorder.create_subscription(kind, f"{NAMESPACE}/{name}", record(name), qos)
    statuses = []
    from std_msgs.msg import String
    recorder.create_subscription(String, f"{NAMESPACE}/stereonet_node/status", lambda m: statuses.append(m.data), 10)
    executor = SingleThreadedExecutor()
    executor.add_node(recorder)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    node = start_node(["--params-file", str(params_file), "-p", f"weights:={params['weights']}",
                       "-p", "status_period:=1.0", "-r", f"__ns:={NAMESPACE}"],
                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node_log: list[str] = []
    threading.Thread(target=lambda: node_log.extend(node.stdout), daemon=True).start()
    try:
        # Warm-up: the first pair, so the node compiles (torch.compile) and allocates before the
        # real run. Best-effort delivery right after discovery can lose it: offer it again until
        # the node answers (each offer is one pair; the node keeps only the newest while busy).
        started = time.monotonic()
        while not warm_outputs and time.monotonic() - started < 600 and node.poll() is None:
            subprocess.run([sys.executable, "-m", "stereonet_ros.play", str(args.bag), "--max-messages", "4",
                            "--wait-for-subscribers", "60"], capture_output=True, text=True, timeout=600)
            waited = time.monotonic()
            while not warm_outputs and time.monotonic() - waited < 5.0:
                time.sleep(0.1)
        time.sleep(1.0 + 3 * model_ms / 1000)  # let any other warm-up offer finish before recording
        recording.set()
        print(f"[live] stereonet_node (pid {node.pid}, {params_file}) ready after {time.monotonic() - started:.0f} s "
              f"warm-up; playing {args.bag.name} ({frames} pairs) at rate {rate:.2f} with stereonet_play")
        played = subprocess.run([sys.executable, "-m", "stereonet_ros.play", str(args.bag), "--rate", f"{rate:.4f}",
                                 "--wait-for-subscribers", "60"], capture_output=True, text=True, timeout=600)
        if played.returncode != 0:
            print(played.stderr, file=sys.stderr)
        deadline = time.monotonic() + max(10.0, 3 * model_ms / 1000)
        while time.monotonic() < deadline:
            with lock:
                if len(received.get("disparity", [])) >= frames:
                    break
            time.sleep(0.1)
    finally:
        stop_node(node)
        executor.shutdown()
        recorder.destroy_node()
        rclpy.try_shutdown()
        with lock:
            writer.close()
    live = received.get("disparity", [])
    if node.returncode not in (0, None) and not live:
        print("[live] the node failed:\n" + "".join(node_log[-20:]), file=sys.stderr)
        return 1
    for msg in live:
        values = np.frombuffer(msg.image.data, dtype=np.float32).reshape(msg.image.height, msg.image.width)
        cv2.imwrite(str(args.output / f"live_disparity_{stamp_to_ns(msg.header.stamp)}.png"),
                    colorize_disparity(values))
    pipeline_ms = _last_status_value(statuses, "pipeline_ms_median")
    span = arrival_s[-1] - arrival_s[0] if len(arrival_s) > 1 else 0.0
    print(f"[live] {len(live)} of {frames} pairs gave a DisparityImage ({len(received.get('depth/image', []))} depth "
          f"images); {((len(arrival_s) - 1) / span) if span else 0:.2f} frames/s at the playback rate; node latency "
          f"(pair complete -> published) median {pipeline_ms:.0f} ms; recorded {live_bag}; PNGs in {args.output}")

    from stereonet_ros import replay
    print(f"[offline] stereonet_replay {args.bag} {offline_bag}")
    code = replay.main([str(args.bag), str(offline_bag), "--params-file", str(params_file), "--weights",
                        params["weights"], "--no-progress"])
    if code != 0:
        return code
    _compare(live, offline_bag)
    return 0 if len(live) == frames else 1


def _last_status_value(statuses: list[str], key: str) -> float:
    import json
    for text in reversed(statuses):
        value = json.loads(text).get(key)
        if value:
            return float(value)
    return float("nan")


def _compare(live, offline_bag: pathlib.Path) -> None:
    from stereonet_ros.messages import stamp_to_ns
    offline = {}
    with contextlib.closing(open_reader(offline_bag)) as reader:
        connections = [c for c in reader.connections if c.topic.endswith("/disparity")]
        for connection, _, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, connection.msgtype)
            offline[stamp_to_ns(msg.header.stamp)] = np.frombuffer(msg.image.data, dtype=np.float32)
    differences = [float(np.abs(np.frombuffer(m.image.data, dtype=np.float32) - offline[stamp_to_ns(m.header.stamp)]).max())
                   for m in live if stamp_to_ns(m.header.stamp) in offline]
    print(f"[offline] {len(offline)} disparities; live vs offline, same stamps: {len(differences)} compared, max "
          f"difference {max(differences) if differences else float('nan'):.2e} px")


if __name__ == "__main__":
    sys.exit(main())
