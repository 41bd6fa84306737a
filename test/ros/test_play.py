"""How stereonet_play meets its readers, and why the demo plays reliable.

The demo's first run on a fresh clone once got 5 of 6 pairs. Measured here (Fast DDS defaults,
a best-effort player into a best-effort reader that appears while the player waits, every writer
matched first and a 1 s margin for the reader's side): the first left image of a run was lost in 4
of 6 runs, the right never; with the shipped large shared-memory profile 0 of 6. Best effort gives
no guarantee, so the demo plays reliable (`demo.play_command`), which repairs what the transport
drops and waits for every acknowledgement; the test holds that way of playing to every message,
under Fast DDS defaults, the harsher case.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from ros_helpers import RELIABLE, Spinner, wait_until
from sensor_msgs.msg import CameraInfo, Image

from stereonet_ros.tools.demo import SAMPLE_BAG, play_command

TOPICS = {"/stereo/left/image_rect": Image, "/stereo/right/image_rect": Image,
          "/stereo/left/camera_info": CameraInfo, "/stereo/right/camera_info": CameraInfo}
PER_TOPIC = 6  # the sample bag: six pairs, each with both CameraInfos


class Counter:
    """Subscriptions on the sample bag's topics, as decompressed by the player; counts arrivals."""

    def __init__(self, node: Node, qos) -> None:
        self.lock, self.counts = threading.Lock(), dict.fromkeys(TOPICS, 0)
        quiet = SubscriptionEventCallbacks(use_default_callbacks=False)
        self.subscriptions = [node.create_subscription(kind, topic, self._count(topic), qos, event_callbacks=quiet)
                              for topic, kind in TOPICS.items()]

    def _count(self, topic):
        def callback(_msg):
            with self.lock:
                self.counts[topic] += 1
        return callback

    def snapshot(self) -> dict[str, int]:
        with self.lock:
            return dict(self.counts)


@contextlib.contextmanager
def started_play(command: list[str]) -> Iterator[subprocess.Popen]:
    """The player with Fast DDS defaults (no profile from this environment), for a ``with``
    block; killed at its end if it is still running (a test that failed or timed out)."""
    env = {key: value for key, value in os.environ.items() if key != "FASTRTPS_DEFAULT_PROFILES_FILE"}
    play = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        yield play
    finally:
        play.kill()  # a no-op once it has exited
        play.communicate()  # reaped, its pipes closed


@pytest.fixture
def peer(context):
    node = Node("play_test_peer", context=context)
    spinner = Spinner(node, context=context)
    yield node
    spinner.stop()
    node.destroy_node()


def test_a_subscriber_the_graph_shows_but_dds_never_matches_is_not_taken_for_a_reader(peer):
    """Reliable readers, a best-effort player: the graph counts the subscriptions, DDS matches
    none. The player must not start on the graph's word (every message would vanish, exit 0,
    nothing said): it waits for a match, then names the topics and the QoS fix."""
    Counter(peer, RELIABLE)
    started = time.monotonic()
    with started_play([sys.executable, "-m", "stereonet_ros.ros.play", str(SAMPLE_BAG), "--wait-for-subscribers",
                       "5"]) as play:
        _, stderr = play.communicate(timeout=60)
    assert play.returncode == 0, stderr
    assert time.monotonic() - started >= 5.0, "the player did not wait for a matched reader"
    assert "no subscriber matched" in stderr and "QoS does not match" in stderr and "--reliable" in stderr, stderr
    for topic in TOPICS:
        assert topic in stderr.split("no subscriber matched", 1)[1], stderr


def test_the_demos_way_of_playing_delivers_every_message_to_a_reader_that_appears_meanwhile(peer):
    """The reader comes after the player's writers (as the node's input QoS follows the player's).
    Three runs, each with a new reader: every message of every topic arrives."""
    for run in range(3):
        with started_play(play_command(SAMPLE_BAG, "--rate", "4")) as play:
            # The player announces each publisher on stderr as it creates it; then the reader appears.
            announced = [play.stderr.readline() for _ in TOPICS]
            assert all("->" in line for line in announced), announced
            counter = Counter(peer, RELIABLE)
            _, stderr = play.communicate(timeout=60)
        assert play.returncode == 0 and f"published {PER_TOPIC * len(TOPICS)} messages" in stderr, stderr
        assert wait_until(lambda: all(n == PER_TOPIC for n in counter.snapshot().values()), timeout=10), (
            f"run {run}: {counter.snapshot()}")
        for subscription in counter.subscriptions:
            peer.destroy_subscription(subscription)
