"""Input QoS that follows the publishers, as rosbag2 does when it records.

With ``qos_reliability: auto`` an input is subscribed reliable when every publisher of the topic
offers reliable, best effort otherwise, decided when its publishers are first seen and again
whenever they change (a driver restarting with other QoS). Why it matters, measured (issue 21):
30 pairs of 640x480 rgb8 at 2 Hz from a reliable publisher with Fast DDS defaults reached a
best-effort subscriber 18 (left) and 16 (right) times; a reliable subscriber got all 30. A
best-effort subscriber turns a reliable publisher's samples into best-effort ones, and large
samples sent back to back are then lost in transport.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABILITY_NAMES = {ReliabilityPolicy.RELIABLE: "reliable", ReliabilityPolicy.BEST_EFFORT: "best_effort"}
WAITING = "waiting for publishers"


def offered_reliability(publisher_infos: list) -> ReliabilityPolicy | None:
    """What a subscriber should ask for to match every publisher and lose nothing it could have:
    RELIABLE when all offer reliable, BEST_EFFORT when any offers only best effort, None without
    publishers (nothing to decide yet). ``publisher_infos``: rclpy TopicEndpointInfo objects."""
    if not publisher_infos:
        return None
    reliable = all(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in publisher_infos)
    return ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT


class InputSubscription:
    """One input topic's subscription, fixed (``reliability`` given) or following its publishers
    (``reliability`` None: call ``refresh()`` from the executor thread, e.g. on a timer).

    node: the rclpy node; msg_type, topic, callback as for create_subscription; depth: history depth;
    on_change(topic, text): told each time the auto choice is made or changes (for the log).
    """

    def __init__(self, node, msg_type: type, topic: str, callback: Callable[[Any], None], *, depth: int,
                 reliability: ReliabilityPolicy | None,
                 on_change: Callable[[str, str], None] = lambda topic, text: None) -> None:
        self.node, self.msg_type, self.topic, self.callback, self.depth = node, msg_type, topic, callback, depth
        self.auto = reliability is None
        self.on_change = on_change
        self.reliability: ReliabilityPolicy | None = None
        self.publishers_seen = 0
        self.subscription = None
        if reliability is not None:
            self._subscribe(reliability)
        else:
            self.refresh()

    @property
    def resolved_topic(self) -> str:
        return self.node.resolve_topic_name(self.topic)

    def describe(self) -> str:
        """The QoS in use: 'reliable', 'best_effort' (with ' (auto)' when chosen from the publishers),
        or 'waiting for publishers'."""
        if self.reliability is None:
            return WAITING
        return RELIABILITY_NAMES[self.reliability] + (" (auto)" if self.auto else "")

    def refresh(self) -> bool:
        """Auto mode: re-read the topic's publishers and re-subscribe if the right reliability changed.
        Publishers that went away keep the last choice (a restarting driver comes back to it).
        Returns whether the subscription was (re)made."""
        if not self.auto:
            return False
        infos = self.node.get_publishers_info_by_topic(self.topic)
        wanted = offered_reliability(infos)
        if wanted is None or wanted == self.reliability:
            self.publishers_seen = len(infos) or self.publishers_seen
            return False
        reliable = sum(info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in infos)
        previous = self.describe()
        self._subscribe(wanted)
        self.publishers_seen = len(infos)
        self.on_change(self.resolved_topic, f"{reliable} of {len(infos)} publisher(s) offer reliable: subscribing "
                       f"{RELIABILITY_NAMES[wanted]}" + (f" (was {previous})" if previous != WAITING else ""))
        return True

    def _subscribe(self, reliability: ReliabilityPolicy) -> None:
        if self.subscription is not None:
            self.node.destroy_subscription(self.subscription)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth, reliability=reliability)
        # Without rclpy's default QoS-event handlers where the subscription may be replaced: a
        # multi-threaded executor can still be adding a destroyed subscription's event handler to
        # its wait set and die of InvalidHandle (ros2/rclpy#1284). Following the publishers, the
        # reliability cannot be incompatible, which is what those handlers would report.
        events = SubscriptionEventCallbacks(use_default_callbacks=not self.auto)
        self.subscription = self.node.create_subscription(self.msg_type, self.topic, self.callback, qos,
                                                          event_callbacks=events)
        self.reliability = reliability


# After the writers matched: the readers match the writers at about the same time, with no event
# on this side; until they have, a reliable sample is repaired by the protocol but a best-effort
# one is dropped. The fake camera and the bag player wait this long for that side.
READER_MATCH_MARGIN_S = 1.0


class MatchedWriters:
    """Readers matched by each of a process's writers, from DDS's own matched events, for a
    publisher that must not send before its subscribers can receive: the graph shows a
    subscription before the writer has matched it, and a volatile writer never delivers what it
    wrote before the match, reliable or not (graph count plus a fixed 2 s once lost the first two
    of 30 left images under heavy load).

    Pass ``events(name)`` as a publisher's event_callbacks; ``wait(node, timeout)`` spins the node
    until every named writer has matched at least one reader.
    """

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def events(self, name: str) -> PublisherEventCallbacks:
        self.counts.setdefault(name, 0)

        def record(info) -> None:
            self.counts[name] = info.current_count
        return PublisherEventCallbacks(matched=record)

    def all_matched(self) -> bool:
        return all(self.counts.values())

    def wait(self, node, timeout: float) -> bool:
        """Whether every writer matched within ``timeout`` s (the node is spun to receive the events)."""
        deadline = time.monotonic() + timeout
        while not self.all_matched() and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        return self.all_matched()
