"""A client of a running `stereonet_node` over DDS: publishes stereo pairs to it and records what it
publishes. The demo and the node benchmark drive the node through it, so they need no rclpy of
their own.

The client is an rclpy node in its own context, spun on a background thread. Outputs arrive in
``received`` (message and arrival wall-clock time, per topic); with a bag path they are also written there
(serialised by rclpy, stored by rosbags), only while ``recording`` is set, so a warm-up frame can
be told apart from the measured ones.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import threading
import time
from collections.abc import Callable, Iterable

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String
from stereo_msgs.msg import DisparityImage

from stereonet_ros.bag.io import OUTPUT_TOPICS, bag_writer, jazzy_typestore
from stereonet_ros.pipeline.messages import mono8_image_fields, stamp_to_ns
from stereonet_ros.ros.node_outputs import ROS_MESSAGES

OUTPUT_CLASSES = {"disparity": DisparityImage, "depth/image": Image, "depth/camera_info": CameraInfo,
                  "confidence": Image}
INPUT_TOPICS = (("left/image_rect", Image), ("right/image_rect", Image), ("left/camera_info", CameraInfo),
                ("right/camera_info", CameraInfo))


class NodeClient:
    """Talks to the node under ``namespace`` ("" = the client's own namespace).

    outputs: the output topics to subscribe to (reliable, depth 10).
    publish_inputs: create best-effort publishers for the four input topics (publish_pair).
    record_bag: write every received output (while ``recording`` is set) to this mcap bag.
    status_topic: record the node's ~/status strings (``statuses``) from this topic.
    diagnostics: record /diagnostics entries of stereonet nodes as (monotonic s, level, message).
    Use as a context manager; it shuts its context down on exit.
    """

    def __init__(self, name: str, *, namespace: str = "", outputs: Iterable[str] = tuple(OUTPUT_CLASSES),
                 publish_inputs: bool = False, record_bag: pathlib.Path | None = None,
                 status_topic: str | None = None, diagnostics: bool = False) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.lock = threading.Lock()
        self.recording = threading.Event()
        self.received: dict[str, list[tuple[object, int]]] = {topic: [] for topic in outputs}
        self.unrecorded = 0  # outputs that arrived while recording was off (warm-up)
        self.statuses: list[str] = []
        prefix = namespace.rstrip("/") + "/" if namespace else ""
        self.writer, self.connections = None, {}
        self._closing = contextlib.ExitStack()
        if record_bag is not None:
            self.writer = self._closing.enter_context(bag_writer(record_bag, "mcap"))
            typestore = jazzy_typestore()
            self.connections = {topic: self.writer.add_connection(prefix + topic, OUTPUT_TOPICS[topic],
                                                                  typestore=typestore) for topic in self.received}
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE)
        for topic in self.received:
            self.node.create_subscription(OUTPUT_CLASSES[topic], prefix + topic, self._store(topic), reliable)
        if status_topic:
            self.node.create_subscription(String, prefix + status_topic, self._store_status, 10)
        self.diagnostics: list[tuple[float, int, str]] = []
        if diagnostics:
            self.node.create_subscription(DiagnosticArray, "/diagnostics", self._store_diagnostics, 50)
        self.publishers = {}
        if publish_inputs:
            best_effort = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                                     reliability=ReliabilityPolicy.BEST_EFFORT)
            self.publishers = {topic: self.node.create_publisher(kind, prefix + topic, best_effort)
                               for topic, kind in INPUT_TOPICS}
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop_spinning = threading.Event()
        self.spinner = threading.Thread(target=self._spin, daemon=True)
        self.spinner.start()

    def _spin(self) -> None:
        # Our own loop with a short wait, so close() can end it and join it before anything the wait
        # set holds is destroyed: Executor.shutdown() from another thread destroys its guard condition
        # while spin() may be building its next wait set, which can then wait forever on nothing
        # (ros2/rclpy#968), and destroying a node another thread waits on is unsupported (ros2/rclpy#663).
        with contextlib.suppress(ExternalShutdownException):  # SIGINT shut the context down
            while not self._stop_spinning.is_set() and self.context.ok():
                self.executor.spin_once(timeout_sec=0.1)

    def _store(self, topic: str) -> Callable:
        def callback(msg) -> None:
            with self.lock:
                if not self.recording.is_set():
                    self.unrecorded += 1
                    return
                self.received[topic].append((msg, time.time_ns()))
                if self.writer is not None:
                    self.writer.write(self.connections[topic], stamp_to_ns(msg.header.stamp), serialize_message(msg))
        return callback

    def _store_status(self, msg: String) -> None:
        with self.lock:
            self.statuses.append(msg.data)

    def _store_diagnostics(self, msg: DiagnosticArray) -> None:
        with self.lock:
            self.diagnostics.extend((time.monotonic(), status.level[0], status.message) for status in msg.status
                                    if status.name.startswith("stereonet_node"))

    def latest_status(self) -> dict | None:
        """The last ~/status received, parsed, or None."""
        with self.lock:
            return json.loads(self.statuses[-1]) if self.statuses else None

    def messages(self, topic: str = "disparity") -> list:
        with self.lock:
            return [msg for msg, _ in self.received[topic]]

    def arrivals(self, topic: str = "disparity") -> list[tuple[int, int]]:
        """(camera stamp, arrival wall-clock time), both ns, per received message: on one machine,
        arrival - stamp is the latency from a stamp taken with time.time_ns()."""
        with self.lock:
            return [(stamp_to_ns(msg.header.stamp), at) for msg, at in self.received[topic]]

    def clear(self) -> None:
        with self.lock:
            for messages in self.received.values():
                messages.clear()

    def wait_until(self, predicate: Callable[[], bool], *, timeout: float, alive: Callable[[], bool] = lambda: True,
                   poll: float = 0.05) -> bool:
        """Poll ``predicate`` until it holds (True), ``timeout`` s pass or ``alive`` fails (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and alive():
            if predicate():
                return True
            time.sleep(poll)
        return predicate()

    def inputs_matched(self) -> bool:
        """Whether the node has subscribed to every input topic the client publishes."""
        return all(publisher.get_subscription_count() for publisher in self.publishers.values())

    def publish_pair(self, left: np.ndarray, right: np.ndarray, *, stamp_ns: int, fx: float, cx_left: float,
                     cx_right: float, cy: float, baseline: float, fy: float | None = None,
                     frame_id: str = "left_optical") -> None:
        """One rectified grey pair (H, W) uint8 with its CameraInfos, all stamped ``stamp_ns``;
        baseline in metres, the rest in pixels (fy defaults to fx)."""
        height, width = left.shape
        for side, image, cx in (("left", left, cx_left), ("right", right, cx_right)):
            tx = 0.0 if side == "left" else -fx * baseline
            info = camera_info_message(stamp_ns, frame_id, width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy,
                                       tx=tx)
            msg = ROS_MESSAGES.image(info.header, mono8_image_fields(image))
            self.publishers[f"{side}/camera_info"].publish(info)
            self.publishers[f"{side}/image_rect"].publish(msg)

    def close(self) -> None:
        self._stop_spinning.set()
        self.spinner.join()  # within one spin_once timeout, 0.1 s, plus the callback in progress
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        with self.lock:
            self.writer = None
            self._closing.close()

    def __enter__(self) -> NodeClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def camera_info_message(stamp_ns: int, frame_id: str, **geometry) -> CameraInfo:
    """An rclpy rectified CameraInfo; ``geometry`` as for rectified_camera_info_fields."""
    return ROS_MESSAGES.camera_info(ROS_MESSAGES.header(stamp_ns, frame_id), **geometry)
