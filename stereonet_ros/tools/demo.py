"""`stereonet_demo`: the main job on built-in defaults, end to end.

0. Runs the model once on the bundled pair: a PNG of left | StereoNet | SGBM | confidence.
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
import json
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

from stereonet_ros.bag import replay
from stereonet_ros.bag.io import bag_reader
from stereonet_ros.core.checkpoint import CheckpointError, shipped_or_random_weights
from stereonet_ros.core.geometry import StereoGeometry
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import SAMPLE_DIR, load_sample_pair
from stereonet_ros.pipeline.messages import stamp_to_ns
from stereonet_ros.pipeline.parameters import load_params_file, predictor_from_params
from stereonet_ros.pipeline.resources import default_params_file, fastdds_profile
from stereonet_ros.tools.node_process import start_node, stop_node
from stereonet_ros.tools.visualize import colorize_disparity, picture_of

SAMPLE_BAG = SAMPLE_DIR / "sample_bag"
NAMESPACE = "/stereo"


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
    try:
        params_file = args.params_file or default_params_file()
        params = load_params_file(params_file)
        if args.weights:
            params["weights"] = args.weights
        args.output.mkdir(parents=True, exist_ok=True)
        weights, trained = _weights(params, args.output)
        params["weights"] = str(weights)
        predictor = predictor_from_params(params)
    except (FileNotFoundError, ValueError, CheckpointError) as error:
        print(f"stereonet_demo: error: {error}", file=sys.stderr)
        return 2
    model_ms = _single_pair(predictor, args.output, trained, params["guide"])
    if args.pair_only:
        return 0
    return _live_and_offline(args, params_file, params, model_ms)


def _weights(params, output: pathlib.Path) -> tuple[pathlib.Path, bool]:
    if params["weights"]:
        return pathlib.Path(params["weights"]).expanduser(), True
    path, trained = shipped_or_random_weights(k=params["k"], refinement_levels=params["refinement_levels"],
                                              folder=output, max_disparity=params["max_disparity"])
    if not trained:  # no shipped weights for this variant yet: show the pipeline end to end anyway, loudly
        print(f"WARNING: no shipped weights for k={params['k']}, refinement_levels={params['refinement_levels']}\n"
              f"WARNING: using an UNTRAINED network (seed 0, {path}): the pictures show the pipeline, not depth "
              "quality.", file=sys.stderr)
    return path, trained


def _single_pair(predictor: StereoPredictor, output: pathlib.Path, trained: bool, guide: str) -> float:
    sample = load_sample_pair()
    predictor.predict(sample.left, sample.right)  # warm-up: first call pays allocation and kernel choice
    start = time.perf_counter()
    predictor.predict(sample.left, sample.right)
    elapsed = time.perf_counter() - start
    picture, prediction = picture_of(predictor, sample.left, sample.right, guide=guide)
    geometry = StereoGeometry(fx=sample.fx, baseline=sample.baseline, cx_offset=sample.cx_left - sample.cx_right)
    depth = geometry.disparity_to_depth(prediction.disparity - geometry.cx_offset)
    out = output / f"{sample.name}_{predictor.config.variant_name}.png"
    # The served output (guided by default), the network alone and SGBM on one colour scale, holes black.
    cv2.imwrite(str(out), picture)
    height, width = sample.left.shape
    finite = np.isfinite(depth)
    print(predictor.describe())
    print(f"weights: {'trained' if trained else 'UNTRAINED (no shipped checkpoint for this variant)'}")
    print(f"[pair] bundled OAK-D Lite pair '{sample.name}', {width}x{height}: model {elapsed * 1000:.0f} ms; "
          f"disparity median {np.median(prediction.disparity):.2f} px; depth median "
          f"{np.median(depth[finite]) if finite.any() else float('nan'):.2f} m; wrote {out}")
    return elapsed * 1000


def _live_and_offline(args, params_file: pathlib.Path, params: dict, model_ms: float) -> int:
    _ros_environment()
    from stereonet_ros.ros.client import NodeClient  # here, so --pair-only runs where rclpy is not installed
    with bag_reader(args.bag) as reader:
        left_images = [c for c in reader.connections if "left/image_rect" in c.topic]
        frames = left_images[0].msgcount if left_images else 0
        period_s = reader.duration / 1e9 / max(frames - 1, 1)
    # Play slowly enough that the model sees every pair: one frame per ~3 model times (the node
    # runs in another process beside the player and the recorder).
    rate = min(1.0, period_s / (3.0 * model_ms / 1000)) if period_s > 0 else 1.0
    live_bag, offline_bag = args.output / "live_output_bag", args.output / "offline_output_bag"
    for path in (live_bag, offline_bag):
        shutil.rmtree(path, ignore_errors=True)
    node = start_node(["--params-file", str(params_file), "-p", f"weights:={params['weights']}",
                       "-p", "status_period:=1.0", "-r", f"__ns:={NAMESPACE}"],
                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    node_log: list[str] = []
    threading.Thread(target=lambda: node_log.extend(node.stdout), daemon=True).start()
    try:
        with NodeClient("stereonet_demo_recorder", namespace=NAMESPACE, record_bag=live_bag,
                        status_topic="stereonet_node/status") as client:
            warm_up_s = _warm_up(client, node, args.bag, model_ms)
            print(f"[live] stereonet_node (pid {node.pid}, {params_file}) ready after {warm_up_s:.0f} s warm-up; "
                  f"playing {args.bag.name} ({frames} pairs) at rate {rate:.2f} with stereonet_play")
            _play(client, args.bag, rate, frames, model_ms)
            live, arrivals, statuses = client.messages(), client.arrivals(), list(client.statuses)
            depth_count = len(client.messages("depth/image"))
    finally:
        stop_node(node)
    if node.returncode not in (0, None) and not live:
        print("[live] the node failed:\n" + "".join(node_log[-20:]), file=sys.stderr)
        return 1
    _report_live(live, arrivals, depth_count, statuses, frames, live_bag, args.output)
    print(f"[offline] stereonet_replay {args.bag} {offline_bag}")
    code = replay.main([str(args.bag), str(offline_bag), "--params-file", str(params_file), "--weights",
                        params["weights"], "--no-progress"])
    if code != 0:
        return code
    _compare(live, offline_bag)
    return 0 if len(live) == frames else 1


def _ros_environment() -> None:
    """Discovery on this machine only, a writable log folder, the large shared-memory profile."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_LOG_DIR", tempfile.mkdtemp(prefix="stereonet_demo_log_"))
    with contextlib.suppress(FileNotFoundError):  # without the profile, Fast DDS's defaults
        os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds_profile()))


def play_command(bag: pathlib.Path, *options: str) -> list[str]:
    """stereonet_play as the demo runs it: reliable, so that every pair arrives. Best effort lost
    the first left image of a run in 4 of 6 runs with Fast DDS defaults (0 of 6 with the shipped
    profile), and the first demo run on a fresh clone once got 5 of 6 pairs; reliable repairs
    what transport drops, and the player waits until every pair is acknowledged."""
    return [sys.executable, "-m", "stereonet_ros.ros.play", str(bag), "--reliable", "--wait-for-subscribers", "60",
            *options]


def _warm_up(client, node: subprocess.Popen, bag: pathlib.Path, model_ms: float) -> float:
    """Offer the first pair until the node answers, so it compiles and allocates before the real
    run (the node keeps only the newest pair while busy, so a pair can still be dropped there:
    hence the repeats). Returns the seconds it took."""
    started = time.monotonic()
    while not client.unrecorded and time.monotonic() - started < 600 and node.poll() is None:
        subprocess.run(play_command(bag, "--max-messages", "4"), capture_output=True, text=True, timeout=600)
        client.wait_until(lambda: client.unrecorded > 0, timeout=5.0)
    time.sleep(1.0 + 3 * model_ms / 1000)  # let any other warm-up offer finish before recording
    client.recording.set()
    return time.monotonic() - started


def _play(client, bag: pathlib.Path, rate: float, frames: int, model_ms: float) -> None:
    played = subprocess.run(play_command(bag, "--rate", f"{rate:.4f}"), capture_output=True, text=True, timeout=600)
    if played.returncode != 0:
        print(played.stderr, file=sys.stderr)
    # The node publishes each frame's depth just after its disparity: wait for both, or the last
    # depth image can still be in flight when the count is taken.
    client.wait_until(lambda: min(len(client.messages()), len(client.messages("depth/image"))) >= frames,
                      timeout=max(10.0, 3 * model_ms / 1000))


def _report_live(live: list, arrivals: list, depth_count: int, statuses: list[str], frames: int,
                 live_bag: pathlib.Path, output: pathlib.Path) -> None:
    for msg in live:
        values = np.frombuffer(msg.image.data, dtype=np.float32).reshape(msg.image.height, msg.image.width)
        cv2.imwrite(str(output / f"live_disparity_{stamp_to_ns(msg.header.stamp)}.png"), colorize_disparity(values))
    pipeline_ms = _last_status_value(statuses, "pipeline_ms_median")
    span = (arrivals[-1][1] - arrivals[0][1]) / 1e9 if len(arrivals) > 1 else 0.0
    print(f"[live] {len(live)} of {frames} pairs gave a DisparityImage ({depth_count} depth images); "
          f"{((len(arrivals) - 1) / span) if span else 0:.2f} frames/s at the playback rate; node latency "
          f"(pair complete -> published) median {pipeline_ms:.0f} ms; recorded {live_bag}; PNGs in {output}")
    if len(live) < frames and statuses:  # say where the missing pairs went: transport, pairing or the model
        last = json.loads(statuses[-1])
        print(f"[live] MISSING {frames - len(live)} pair(s); the node's counters (warm-up included): received "
              f"{last.get('received')}, missing in transport {last.get('missing')}, without a partner "
              f"{last.get('unmatched')}, dropped while the model was busy {last.get('dropped_stale')}, errors "
              f"{last.get('errors') or 'none'}", file=sys.stderr)


def _last_status_value(statuses: list[str], key: str) -> float:
    for text in reversed(statuses):
        value = json.loads(text).get(key)
        if value:
            return float(value)
    return float("nan")


def _compare(live, offline_bag: pathlib.Path) -> None:
    offline = {}
    with bag_reader(offline_bag) as reader:
        connections = [c for c in reader.connections if c.topic.endswith("/disparity")]
        for connection, _, raw in reader.messages(connections=connections):
            msg = reader.deserialize(raw, connection.msgtype)
            offline[stamp_to_ns(msg.header.stamp)] = np.frombuffer(msg.image.data, dtype=np.float32)
    differences = [float(np.abs(np.frombuffer(m.image.data, dtype=np.float32) - offline[stamp]).max())
                   for m in live if (stamp := stamp_to_ns(m.header.stamp)) in offline]
    print(f"[offline] {len(offline)} disparities; live vs offline, same stamps: {len(differences)} compared, max "
          f"difference {max(differences) if differences else float('nan'):.2e} px")


if __name__ == "__main__":
    sys.exit(main())
