"""`stereonet_bench delivery`: how many of a camera driver's pairs reach `stereonet_node`.

For each configuration, the node runs as its own process with the shipped YAML (and the input QoS
given), `stereonet_fake_camera` runs as another with the publisher's QoS and Fast DDS settings, and
the node's own `~/status` counters (`received`, per side, and images left without a partner) say
what arrived. Nobody subscribes to the node's outputs, so it computes nothing and the count is the
transport's alone. A measurement, not a test: loss depends on the machine's load and its
shared-memory limits. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import subprocess
import sys
import tempfile
import time

from stereonet_ros.pipeline.resources import default_params_file, fastdds_profile
from stereonet_ros.ros.client import NodeClient
from stereonet_ros.ros.fake_camera import add_stream_options
from stereonet_ros.tools.node_process import start_node, stop_node

# (publisher reliability, the shipped Fast DDS profile in the publisher's process, node qos_reliability).
# The node always runs with the shipped profile: its main() sets it unless one is set already.
ROWS = (("reliable", False, "auto"), ("reliable", False, "best_effort"), ("best_effort", False, "auto"),
        ("best_effort", True, "auto"), ("reliable", False, "reliable"))


def fastdds_env(*, profile: bool) -> dict[str, str]:
    """This process's environment with Fast DDS defaults, or with the shipped profile."""
    env = {key: value for key, value in os.environ.items() if key != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(fastdds_profile())
    return env


def deliver(observer: NodeClient, node: subprocess.Popen, *, size: str, count: int, rate: float,
            reliability: str, profile: bool) -> dict:
    """Runs the fake camera once against the node; returns the changes of the node's counters
    (received, unmatched, missing: per side), its input QoS and the diagnostics (level, message)
    meanwhile."""
    before = observer.latest_status()
    started = time.monotonic()
    camera = subprocess.run([sys.executable, "-m", "stereonet_ros.ros.fake_camera", "--size", size, "--count",
                             str(count), "--rate", str(rate), "--reliability", reliability],
                            env=fastdds_env(profile=profile), capture_output=True, text=True, timeout=count / rate + 90)
    if camera.returncode != 0 or f"sent {count}" not in camera.stdout:
        raise RuntimeError(f"the fake camera failed: {camera.stdout}{camera.stderr}")
    if node.poll() is not None:
        raise RuntimeError(f"stereonet_node exited with {node.returncode}")
    arrived = lambda status: all(status["received"][side] - before["received"][side] >= count  # noqa: E731
                                 for side in ("left", "right"))
    observer.wait_until(lambda: arrived(observer.latest_status()), timeout=5.0)
    after = observer.latest_status()
    time.sleep(1.5)  # one more diagnostics period covers the last images
    with observer.lock:
        diagnostics = [(level, message) for at, level, message in observer.diagnostics if at >= started]
    return {key: {side: after[key][side] - before[key][side] for side in ("left", "right")}
            for key in ("received", "unmatched", "missing")} | {"input_qos": after["input_qos"],
                                                                "diagnostics": diagnostics}


@contextlib.contextmanager
def running_node(*, qos: str, log: pathlib.Path, startup_timeout: float = 120.0, outputs: tuple[str, ...] = (),
                 params: tuple[str, ...] = ()):
    """stereonet_node with the shipped YAML, ``qos_reliability`` = qos, status every second, and
    ``params`` ("name:=value") on top; yields (observer, process) once its first status has
    arrived. The observer subscribes to ``outputs`` (none: the node computes nothing)."""
    with open(log, "w") as output:
        process = start_node(["--params-file", str(default_params_file()), "-p", f"qos_reliability:={qos}",
                              "-p", "status_period:=1.0", *[item for p in params for item in ("-p", p)]],
                             env=fastdds_env(profile=False), stdout=output, stderr=subprocess.STDOUT)
    observer = NodeClient("stereonet_delivery_observer", outputs=outputs, status_topic="/stereonet_node/status",
                          diagnostics=True)
    try:
        if not observer.wait_until(lambda: observer.latest_status() is not None, timeout=startup_timeout,
                                   alive=lambda: process.poll() is None):
            raise RuntimeError(f"stereonet_node sent no status in {startup_timeout:g} s: {log.read_text()[-2000:]}")
        yield observer, process
    finally:
        observer.close()
        stop_node(process)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stereonet_bench delivery", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_stream_options(parser, sizes="384x288,640x480,1280x720")
    return parser


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"stereonet_bench delivery: {args.count} rgb8 pairs at {args.rate:g} Hz per run, the node with the "
          "shipped YAML (profile: the node sets the shipped Fast DDS profile for itself)\n")
    print("| publisher | publisher's Fast DDS | node `qos_reliability` | size | left received | right received "
          "| unmatched left / right | node's input QoS | WARN |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as folder:
        for index, (publisher, publisher_profile, qos) in enumerate(ROWS):
            with running_node(qos=qos, log=pathlib.Path(folder) / f"node{index}.log") as (
                    observer, process):
                for size in args.sizes.split(","):
                    result = deliver(observer, process, size=size, count=args.count, rate=args.rate,
                                     reliability=publisher, profile=publisher_profile)
                    warned = any(level == 1 and "being lost" in message for level, message in result["diagnostics"])
                    print(f"| {publisher} | {'shipped profile' if publisher_profile else 'defaults'} | {qos} | {size} "
                          f"| {result['received']['left']} / {args.count} | {result['received']['right']} / "
                          f"{args.count} | {result['unmatched']['left']} / {result['unmatched']['right']} | "
                          f"{result['input_qos'].get('/left/image_rect', '?')} | {'yes' if warned else 'no'} |",
                          flush=True)
    return 0

