"""Helpers for tests that talk to real nodes over loopback DDS."""

from __future__ import annotations

import array
import contextlib
import subprocess
import threading
import time

import numpy as np
import torch
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from stereonet_ros.core.checkpoint import save_checkpoint
from stereonet_ros.core.model import build_stereonet
from stereonet_ros.ros.client import camera_info_message
from stereonet_ros.ros.node import StereoNetNode

FX, BASELINE, CX_LEFT, CX_RIGHT, CY = 400.0, 0.12, 50.0, 46.0, 30.0
CONSTANT_K, CONSTANT_LEVELS, CONSTANT_D, CONSTANT_CHANNELS = 3, 1, 63, 8
# Zero cost -> soft argmin at the mean candidate ((N-1)/2 = 3.5 of 8) -> 28 px at full resolution.
CONSTANT_DISPARITY = 28.0

RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)


def replaceable_publisher(node, msg_type, topic, qos):
    """A publisher a test may destroy while an executor spins its node: without rclpy's default
    QoS-event handler, which a multi-threaded executor can still be adding to its wait set after
    the publisher is destroyed, killing the executor thread with InvalidHandle (ros2/rclpy#1284)."""
    return node.create_publisher(msg_type, topic, qos,
                                 event_callbacks=PublisherEventCallbacks(use_default_callbacks=False))


def write_constant_checkpoint(path, *, k=CONSTANT_K, levels=CONSTANT_LEVELS):
    """A real checkpoint whose network outputs a known constant disparity: the cost filter's last
    layer and the refinement heads are zero, so every level passes the mean candidate through."""
    torch.manual_seed(0)
    model = build_stereonet(k=k, refinement_levels=levels, max_disparity=CONSTANT_D, channels=CONSTANT_CHANNELS)
    with torch.no_grad():
        model.cost_filter.layers[-1].weight.zero_()
        model.cost_filter.layers[-1].bias.zero_()
        for refinement in model.refinements:
            refinement.output.weight.zero_()
            refinement.output.bias.zero_()
    return save_checkpoint(path, model.eval(), metadata={"data": "test: constant output"})


def make_image(stamp_ns, *, width=96, height=64, encoding="mono8", frame_id="left_optical", seed=0, data=None):
    msg = Image()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.header.frame_id = frame_id
    msg.height, msg.width, msg.encoding = height, width, encoding
    channels = {"mono8": 1, "rgb8": 3, "bgr8": 3}.get(encoding, 1)
    msg.step = width * channels
    if data is None:
        data = np.random.default_rng(seed).integers(0, 256, height * width * channels, dtype=np.uint8).tobytes()
    msg.data = array.array("B", data)
    return msg


def make_info(stamp_ns, *, side, width=96, height=64, baseline=BASELINE, frame_id="left_optical"):
    return camera_info_message(stamp_ns, frame_id, width=width, height=height, fx=FX,
                               cx=CX_LEFT if side == "left" else CX_RIGHT, cy=CY,
                               tx=0.0 if side == "left" else -FX * baseline)


class Spinner:
    """Spins nodes on a background executor; stop() joins it."""

    def __init__(self, *nodes, context=None):
        self.executor = MultiThreadedExecutor(num_threads=2, context=context)
        for node in nodes:
            self.executor.add_node(node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def stop(self):
        self.executor.shutdown(timeout_sec=5.0)
        self.thread.join(timeout=5.0)


class Collector:
    """Subscribes to the node's outputs and records what arrives."""

    def __init__(self, node, *, prefix=""):
        from sensor_msgs.msg import PointCloud2
        from stereo_msgs.msg import DisparityImage

        self.lock = threading.Lock()
        self.messages = {"disparity": [], "depth/image": [], "depth/camera_info": [], "confidence": [], "points2": []}
        types = {"disparity": DisparityImage, "depth/image": Image, "depth/camera_info": CameraInfo,
                 "confidence": Image, "points2": PointCloud2}
        # Destroyable while spinning (see replaceable_publisher): no default QoS-event handlers.
        quiet = SubscriptionEventCallbacks(use_default_callbacks=False)
        self.subscriptions = [node.create_subscription(types[t], prefix + t, self._store(t), RELIABLE,
                                                       event_callbacks=quiet) for t in self.messages]

    def _store(self, topic):
        def callback(msg):
            with self.lock:
                self.messages[topic].append(msg)
        return callback

    def count(self, topic="disparity"):
        with self.lock:
            return len(self.messages[topic])

    def wait_for(self, count, topic="disparity", timeout=20.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.count(topic) >= count:
                return True
            time.sleep(0.02)
        return False


@contextlib.contextmanager
def ended(process: subprocess.Popen, *, grace: float = 10.0):
    """Yields ``process`` and makes sure it has ended on the way out, however the block is left
    (a failed assert included): killed where it still runs, then reaped, so no test leaves a node
    or a tool behind. A process the block ended itself (a signal, communicate) keeps its status."""
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=grace)  # reaped: no zombie (a reader thread of its output sees the end)


def wait_until(predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Driver:
    """Stands in for a camera driver beside a node running as its own process: a peer node that
    publishes the four rectified inputs (reliable) under ``namespace`` and collects the node's
    outputs (``out``); close() when done."""

    def __init__(self, context, *, namespace: str = "", name: str = "test_driver") -> None:
        prefix = f"{namespace}/" if namespace else ""
        self.peer = Node(name, context=context)
        self.pubs = {topic: self.peer.create_publisher(kind, prefix + topic, RELIABLE) for topic, kind in
                     (("left/image_rect", Image), ("right/image_rect", Image),
                      ("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo))}
        self.out = Collector(self.peer, prefix=prefix)
        self.spinner = Spinner(self.peer, context=context)

    def connected(self) -> bool:
        """The node subscribes to every input and publishes every output."""
        return (all(p.get_subscription_count() > 0 for p in self.pubs.values())
                and all(s.get_publisher_count() > 0 for s in self.out.subscriptions))

    def send(self, stamp: int, *, views: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One pair stamped ``stamp`` (ns) with its camera infos: ``views`` (left, right RGB uint8
        images of make_info's size) as rgb8, or make_image's mono8 texture."""
        for side in ("left", "right"):
            self.pubs[f"{side}/camera_info"].publish(make_info(stamp, side=side))
        for side, seed in (("left", 0), ("right", 3)):
            if views is None:
                image = make_image(stamp, seed=seed)
            else:
                view = views[0 if side == "left" else 1]
                image = make_image(stamp, encoding="rgb8", frame_id=f"{side}_optical", data=view.tobytes())
            self.pubs[f"{side}/image_rect"].publish(image)

    def close(self) -> None:
        self.spinner.stop()
        self.peer.destroy_node()


class Rig:
    """A StereoNet node plus a test node that publishes inputs and collects outputs."""

    def __init__(self, context, checkpoint, **params):
        # guide none: the network's constant answer, exactly (test_node_guide.py tests the guide)
        overrides = {"k": 3, "refinement_levels": 1, "max_disparity": CONSTANT_D, "weights": str(checkpoint),
                     "device": "cpu", "qos_reliability": "reliable", "qos_depth": 10, "compile": False,
                     "guide": "none", **params}
        self.node = StereoNetNode(context=context,
                                  parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        self.peer = Node("test_peer", context=context)
        qos = RELIABLE
        compressed = overrides.get("image_transport") == "compressed"
        image = (CompressedImage, "/compressed") if compressed else (Image, "")
        self.pubs = {name: replaceable_publisher(self.peer, kind, name + suffix, qos) for name, kind, suffix in
                     (("left/image_rect", *image), ("right/image_rect", *image),
                      ("left/camera_info", CameraInfo, ""), ("right/camera_info", CameraInfo, ""))}
        self.out = Collector(self.peer)
        self.spinner = Spinner(self.node, self.peer, context=context)
        assert wait_until(lambda: all(p.get_subscription_count() > 0 for p in self.pubs.values())
                          and self.node.pub_disparity.get_subscription_count() > 0), "discovery failed"

    def send(self, stamp, *, right_stamp=None, info=True, left=None, right=None, infos=None, **image_kwargs):
        right_stamp = stamp if right_stamp is None else right_stamp
        if info:
            left_info, right_info = infos or (make_info(stamp, side="left"), make_info(right_stamp, side="right"))
            self.pubs["left/camera_info"].publish(left_info)
            self.pubs["right/camera_info"].publish(right_info)
        self.pubs["left/image_rect"].publish(left or make_image(stamp, seed=1, **image_kwargs))
        self.pubs["right/image_rect"].publish(right or make_image(right_stamp, seed=2, frame_id="right_optical",
                                                                  **image_kwargs))

    def close(self):
        self.spinner.stop()
        self.node.stop()
        self.node.destroy_node()
        self.peer.destroy_node()
