"""`stereonet_bench node`: the node end to end over loopback DDS, next to the model alone.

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
import json
import os
import pathlib
import statistics
import subprocess
import tempfile
import time

from stereonet_ros.core.checkpoint import shipped_or_random_weights
from stereonet_ros.core.matcher import GUIDES
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.pipeline.parameters import SPECS
from stereonet_ros.pipeline.resources import fastdds_profile
from stereonet_ros.tools.bench.common import add_node_defaults, guide_frame_ms, model_only_ms, scaled_sample
from stereonet_ros.tools.node_process import start_node, stop_node


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench node", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="640x480,960x540", help="comma-separated WxH list")
    add_node_defaults(parser)
    parser.add_argument("--weights", default="", help="checkpoint (default: shipped, else random weights: speed "
                                                       "does not depend on their values)")
    parser.add_argument("--no-compile", action="store_true", help="node and model-only timing without torch.compile")
    parser.add_argument("--rate", type=float, default=15.0, help="publish rate in Hz")
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement time per size")
    parser.add_argument("--guide", choices=GUIDES, default=SPECS["guide"].default,
                        help="the node's guide parameter (default: the node's, %(default)s); the frame's work is "
                             "also timed in this process without and with the guide (its ratio, the issue-43 budget)")
    parser.add_argument("--input-scales", default=f"{SPECS['input_scale'].default:g}", metavar="S,S,...",
                        help="input_scale values of the in-process guide timing (the node runs at the first)")
    parser.add_argument("--soak", type=float, default=0.0, metavar="MINUTES",
                        help="soak mode: run the first size this long, report every minute")
    return parser


def _weights(args, workdir: pathlib.Path) -> tuple[str, str]:
    if args.weights:
        return args.weights, args.weights
    path, trained = shipped_or_random_weights(k=args.k, refinement_levels=args.refinement_levels, folder=workdir)
    return str(path), "shipped" if trained else "random init (timing only)"


def _rss_mb(pid: int) -> float:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds_profile()))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from stereonet_ros.ros.client import NodeClient  # rclpy only once the environment above is set

    sizes = [tuple(int(v) for v in size.split("x")) for size in args.sizes.split(",")]
    weights, weights_note = _weights(args, pathlib.Path(tempfile.mkdtemp(prefix="stereonet_bench_")))
    node = start_node(["-p", f"k:={args.k}", "-p", f"refinement_levels:={args.refinement_levels}",
                       "-p", f"weights:={weights}", "-p", f"precision:={args.precision}", "-p", "device:=cpu",
                       "-p", "status_period:=2.0", "-p", f"compile:={'false' if args.no_compile else 'true'}",
                       "-p", f"guide:={args.guide}", "-p", f"input_scale:={float(args.input_scales.split(',')[0])}"],
                      stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        with NodeClient("stereonet_bench_peer", outputs=("disparity",), publish_inputs=True,
                        status_topic="stereonet_node/status") as client:
            client.recording.set()
            if not client.wait_until(client.inputs_matched, timeout=60, alive=lambda: node.poll() is None):
                raise RuntimeError("the node did not come up (run stereonet_node by hand to see why)")
            print(f"stereonet_bench node: K={args.k}, refinement_levels={args.refinement_levels}, {args.precision}"
                  f"{'' if args.no_compile else ' compiled'}, weights {weights_note}, publishing at {args.rate:g} Hz, "
                  f"Fast DDS profile {os.environ['FASTRTPS_DEFAULT_PROFILES_FILE']}", flush=True)
            rows = [_measure(client, node, args, weights, width, height)
                    for width, height in (sizes[:1] if args.soak else sizes)]
    finally:
        stop_node(node)
    print(f"{'size':>9} | {'model-only ms':>13} | {'node fps':>8} | {'latency ms (median)':>19} | "
          f"{'p90 ms':>7} | {'received/sent':>13}  (node: guide {args.guide})")
    for row in rows:
        print(f"{row['size']:>9} | {row['model_ms']:13.0f} | {row['fps']:8.2f} | {row['latency_ms']:19.0f} | "
              f"{row['p90_ms']:7.0f} | {row['received']:>6}/{row['sent']:<6}")
    print(f"the frame's work in this process, medians (guide sgbm against none, same pair, alternating; the "
          f"guided frame's stages, core/guide.py StageSeconds):\n"
          f"{'size':>9} | {'input_scale':>11} | {'none ms':>8} | {'sgbm ms':>8} | {'ratio':>6} | {'matcher':>7} | "
          f"{'network':>7} | {'wait':>6} | {'fusion':>6} | {'pipelined ms (fps)':>18}")
    for row in rows:
        for scale, t in row["guide"].items():
            print(f"{row['size']:>9} | {scale:11g} | {t['none']:8.0f} | {t['sgbm']:8.0f} | "
                  f"{t['sgbm'] / t['none']:5.2f}x | {t['matcher']:7.1f} | {t['network']:7.1f} | {t['wait']:6.1f} | "
                  f"{t['fusion']:6.1f} | {t['pipelined']:8.0f} ({1e3 / t['pipelined']:6.1f})")
    return 0


def _measure(client, node, args, weights: str, width: int, height: int) -> dict:
    """One size: the model alone in this process, then the node over DDS at the publish rate."""
    left, right, calibration = scaled_sample(width, height)
    predictor = StereoPredictor.from_checkpoint(weights, device="cpu", precision=args.precision,
                                                compile_model=not args.no_compile)
    model_ms = model_only_ms(predictor, left, right)
    guide = {scale: guide_frame_ms(predictor, left, right, input_scale=scale)
             for scale in (float(v) for v in args.input_scales.split(",") if v)}

    def publish(seconds: float, soak: bool = False) -> list[int]:
        return _publish(client, left, right, calibration, args.rate, seconds, soak_pid=node.pid if soak else None)
    # The node compiles on its first frame of a new size: publish until it answers, then measure.
    deadline = time.monotonic() + 240.0
    while not client.messages() and time.monotonic() < deadline:
        publish(1.0)
    if not client.messages():
        raise RuntimeError("the node produced no disparity (compilation or start-up failed?)")
    client.clear()
    seconds = args.soak * 60 if args.soak else args.seconds
    sent = publish(seconds + 3.0, soak=bool(args.soak))
    time.sleep(2.0)
    # Skip the first 3 s after the first output: warm-up (allocation, kernel selection) is not steady state.
    arrivals = client.arrivals()
    first = arrivals[0][1] if arrivals else 0.0
    steady = [(stamp, at) for stamp, at in arrivals if at >= first + 3_000_000_000]
    _print_node_timers(client)
    return {**_row(width, height, steady, model_ms, len(sent)), "guide": guide}


def _print_node_timers(client) -> None:
    """The node's own timers (its ~/status): how much of a frame is outside the network."""
    with client.lock:
        status = json.loads(client.statuses[-1]) if client.statuses else None
    if not status or not status.get("inference_ms_median"):
        print("  (no node status received)")
        return
    inference, frame = status["inference_ms_median"], status["frame_ms_median"]
    print(f"  node timers (median): decode {status['decode_ms_median']:.1f} ms, inference {inference:.0f} ms, "
          f"whole frame {frame:.0f} ms: outside the network {frame - inference:.1f} ms "
          f"({100 * (frame - inference) / inference:.1f} % of it)", flush=True)


def _publish(client, left, right, calibration: dict, rate: float, seconds: float, *,
             soak_pid: int | None = None) -> list[int]:
    """Publish the pair at ``rate`` Hz for ``seconds`` with fresh stamps; in a soak, report the
    node's memory and latency every minute. Returns the stamps sent."""
    sent: list[int] = []
    period = 1.0 / rate
    start = time.monotonic()
    next_report = start + 60.0
    while time.monotonic() - start < seconds:
        stamp = time.time_ns()
        client.publish_pair(left, right, stamp_ns=stamp, frame_id="bench_left_optical", **calibration)
        sent.append(stamp)
        if soak_pid is not None and time.monotonic() >= next_report:
            recent = [(at - sent_at) / 1e6 for sent_at, at in client.arrivals() if sent_at >= stamp - 60_000_000_000]
            print(f"[soak] minute {len(sent) * period / 60:5.1f}: node RSS {_rss_mb(soak_pid):7.1f} MB, latency "
                  f"median {statistics.median(recent) if recent else float('nan'):6.0f} ms over {len(recent)} frames",
                  flush=True)
            next_report += 60.0
        time.sleep(max(0.0, start + len(sent) * period - time.monotonic()))
    return sent


def _row(width: int, height: int, arrivals: list[tuple[int, int]], model_ms: float, sent: int) -> dict:
    """Frames/s and latency (ms) from (stamp, arrival) pairs in ns."""
    latencies = sorted((received - stamp) / 1e6 for stamp, received in arrivals)
    span = (arrivals[-1][1] - arrivals[0][1]) / 1e9 if len(arrivals) > 1 else 0.0
    return {"size": f"{width}x{height}", "model_ms": model_ms,
            "fps": (len(arrivals) - 1) / span if span > 0 else 0.0,
            "latency_ms": statistics.median(latencies) if latencies else float("nan"),
            "p90_ms": latencies[int(0.9 * (len(latencies) - 1))] if latencies else float("nan"),
            "received": len(arrivals), "sent": sent}

