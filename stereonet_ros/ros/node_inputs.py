"""The node's input side, all on the executor thread: the four input subscriptions (their QoS,
ros/qos.py), pairing by stamp (pipeline/sync.py), counting what was lost on the way, and handing
each complete pair to the inference thread's mailbox (pipeline/serving.py). Cheap by design: no
conversion happens here."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from stereonet_ros.pipeline.messages import stamp_to_ns
from stereonet_ros.pipeline.sync import SequenceGaps, StampGaps, StereoSynchronizer
from stereonet_ros.ros.qos import InputSubscription

INFO_WAIT_S = 0.1  # a pair waiting for its own CameraInfo gets at most ~this before the latched one is used
QOS_REFRESH_S = 0.5  # qos_reliability auto: how often the input topics' publishers are looked at
SIDES = ("left", "right")


class NodeInputs:
    """Subscriptions, pairing and loss counts of ``node``; complete pairs go to ``mailbox`` as
    (frame, time.monotonic() when complete). stats, health: the node's Stats and HealthMonitor;
    report_error(kind, message): counted and throttled."""

    def __init__(self, node: Node, params: dict[str, Any], *, mailbox, stats, health,
                 report_error: Callable[[str, str], None]) -> None:
        self._node, self._mailbox, self._stats, self._health = node, mailbox, stats, health
        self._report_error = report_error
        slop_ns = int(params["slop"] * 1e9) if params["sync"] == "approximate" else 0
        self.sync = StereoSynchronizer(slop_ns=slop_ns, queue_size=params["queue_size"])
        self._stamp_gaps = {side: StampGaps() for side in SIDES}
        self._sequence_gaps = {side: SequenceGaps() for side in SIDES}
        self.missing = {side: 0 for side in SIDES}
        self._pair_waited = False
        reliability = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT,
                       "auto": None}[params["qos_reliability"]]
        compressed = params["image_transport"] == "compressed"
        # image_transport's naming: the compressed stream of image_rect is image_rect/compressed.
        suffix = "/compressed" if compressed else ""
        image = "image_raw" if params["rectify"] else "image_rect"
        self.image_topics = {side: node.resolve_topic_name(f"{side}/{image}{suffix}") for side in SIDES}
        self.info_topics = ", ".join(node.resolve_topic_name(f"{side}/camera_info") for side in SIDES)
        self.subscriptions: dict[str, InputSubscription] = {}
        for side in SIDES:
            for key, kind, topic, callback in ((side, CompressedImage if compressed else Image,
                                                f"{side}/{image}{suffix}", self._image_callback(side)),
                                               (f"{side}/camera_info", CameraInfo, f"{side}/camera_info",
                                                self._info_callback(side))):
                self.subscriptions[key] = InputSubscription(node, kind, topic, callback, depth=params["qos_depth"],
                                                            reliability=reliability, on_change=self._qos_chosen)
        if reliability is None:
            node.create_timer(QOS_REFRESH_S, self._refresh_qos)
        node.create_timer(INFO_WAIT_S, self._flush_waiting_pair)

    def qos(self) -> dict[str, str]:
        """Input topic -> the QoS its subscription uses now (see ros/qos.py)."""
        return {subscription.resolved_topic: subscription.describe() for subscription in self.subscriptions.values()}

    def image_qos(self) -> dict[str, str]:
        """Side -> the QoS its image subscription uses now."""
        return {side: self.subscriptions[side].describe() for side in SIDES}

    def _qos_chosen(self, topic: str, text: str) -> None:
        self._node.get_logger().info(f"{topic}: {text}")

    def _refresh_qos(self) -> None:
        for subscription in self.subscriptions.values():
            subscription.refresh()

    def _image_callback(self, side: str):
        def callback(msg, info) -> None:
            stamp = stamp_to_ns(msg.header.stamp)
            self._stats.received[side] += 1
            missing = self._missing_before(side, stamp, info)
            self.missing[side] += missing
            self._health.received(side, missing_before=missing)
            unmatched = dict(self.sync.unmatched)
            frame = self.sync.add_image(side, stamp, msg)
            for other, count in self.sync.unmatched.items():
                if count > unmatched[other]:
                    self._health.unpaired(other, count - unmatched[other])
            self._offer(frame)
        return callback

    def _missing_before(self, side: str, stamp: int, info: dict) -> int:
        """Images of ``side`` lost just before this one: from the publisher's sequence numbers where
        the topic has one publisher (exact), else from gaps in the stamps (needs a few frames)."""
        by_stamp = self._stamp_gaps[side].observe(stamp)
        sequence = info.get("publication_sequence_number")
        if sequence is None or self._node.count_publishers(self.image_topics[side]) != 1:
            return by_stamp
        return self._sequence_gaps[side].observe(sequence)

    def _info_callback(self, side: str):
        def callback(msg) -> None:
            self._offer(self.sync.add_info(side, stamp_to_ns(msg.header.stamp), msg))
        return callback

    def _flush_waiting_pair(self) -> None:
        # Timers and callbacks share the executor thread, so this flag needs no lock.
        if not self.sync.waiting_for_info:
            self._pair_waited = False
        elif not self._pair_waited:
            self._pair_waited = True  # flush on the next tick: it will have waited >= INFO_WAIT_S
        else:
            self._pair_waited = False
            self._offer(self.sync.flush_waiting())

    def _offer(self, frame) -> None:
        if frame is None:
            if self.sync.waiting_for_info and self.sync.missing_info_sides():
                self._report_error("missing_camera_info", "image pair received but no CameraInfo yet on "
                                   + ", ".join(f"{side}/camera_info" for side in self.sync.missing_info_sides())
                                   + "; waiting (depth needs the calibration)")
            return
        self._health.record("pair")
        if self._mailbox.put((frame, time.monotonic())):
            self._stats.dropped_stale += 1  # the model is slower than the camera: keep the newest
            self._health.record("dropped")
