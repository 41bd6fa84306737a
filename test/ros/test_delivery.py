"""Inputs that arrive: a camera driver in its own process publishes 30 pairs at 2 Hz to the node,
started with the shipped YAML as a user starts it, and the node's own counters say what arrived.

Counted, not assumed: with a reliable driver (Fast DDS defaults) every pair must arrive at camera
sizes (the node subscribes reliable because qos_reliability auto follows the publishers), and so
with a best-effort driver that runs with the shipped Fast DDS profile. A best-effort driver with
Fast DDS defaults may lose images (that is the transport, measured in the README); whenever it
loses more than 10 % of a side's images, the node's diagnostics must say so, with the fix.
"""

from __future__ import annotations

import pytest

from stereonet_ros.tools.delivery_bench import deliver, running_node

PAIRS, RATE = 30, 2.0


@pytest.fixture(scope="module")
def shipped_node(tmp_path_factory):
    """stereonet_node as its own process with config/stereonet.yaml as shipped (qos_reliability
    auto; the node sets the shipped Fast DDS profile for itself), status every second."""
    with running_node(qos="auto", log=tmp_path_factory.mktemp("node") / "node.log") as running:
        yield running


def _deliver(shipped_node, *, size: str, reliability: str, profile: bool) -> dict:
    observer, process = shipped_node
    return deliver(observer, process, size=size, count=PAIRS, rate=RATE, reliability=reliability, profile=profile)


@pytest.mark.parametrize("size", ["640x480", "1280x720"])
def test_a_reliable_driver_with_fast_dds_defaults_delivers_every_pair(shipped_node, size):
    result = _deliver(shipped_node, size=size, reliability="reliable", profile=False)
    assert result["received"] == {"left": PAIRS, "right": PAIRS}, result
    assert result["unmatched"] == {"left": 0, "right": 0}, result
    assert result["input_qos"]["/left/image_rect"] == "reliable (auto)", result["input_qos"]


def test_a_best_effort_driver_with_the_shipped_profile_delivers_every_pair(shipped_node):
    result = _deliver(shipped_node, size="640x480", reliability="best_effort", profile=True)
    assert result["input_qos"]["/left/image_rect"] == "best_effort (auto)", result["input_qos"]
    assert result["received"] == {"left": PAIRS, "right": PAIRS}, result
    assert result["unmatched"] == {"left": 0, "right": 0}, result


def test_a_best_effort_driver_with_defaults_that_loses_images_gets_the_warning(shipped_node):
    result = _deliver(shipped_node, size="640x480", reliability="best_effort", profile=False)
    assert result["input_qos"]["/left/image_rect"] == "best_effort (auto)", result["input_qos"]
    warnings = [message for level, message in result["diagnostics"] if level == 1 and "being lost" in message]
    for side in ("left", "right"):
        if result["received"][side] < 0.9 * PAIRS:  # more than 10 % lost: the node must have said so
            assert any(f"{side}: " in message and "FASTRTPS_DEFAULT_PROFILES_FILE" in message
                       for message in warnings), result
    print(f"best effort, Fast DDS defaults, 640x480: received {result['received']}, warnings {len(warnings)}")


def test_a_camera_faster_than_the_model_costs_whole_pairs_counted_as_dropped(tmp_path):
    """The node computing (a subscriber on disparity, the default variant without compilation)
    fed 30 pairs at 15 Hz, faster than it can work on any CPU it runs on: every image of both sides
    arrives and the pairs it has no time for are dropped whole in its one-pair mailbox, counted as
    dropped (the diagnostics say so), never as lost input. The driver runs with the shipped Fast
    DDS profile: with Fast DDS defaults a driver whose 640x480 images go over UDP fragments lost
    1-5 of 200 left images to a node keeping both cores busy, reliable or not (README)."""
    pairs, rate = 30, 15.0
    with running_node(qos="auto", log=tmp_path / "node.log", outputs=("disparity",),
                      params=("compile:=false",)) as (observer, process):
        result = deliver(observer, process, size="640x480", count=pairs, rate=rate, reliability="reliable",
                         profile=True)
        observer.wait_until(lambda: observer.latest_status()["frames"] + observer.latest_status()["dropped_stale"]
                            >= pairs, timeout=60)
        status = observer.latest_status()
        with observer.lock:
            diagnostics = [message for _, level, message in observer.diagnostics if level == 1]
    assert result["received"] == {"left": pairs, "right": pairs}, result
    assert result["unmatched"] == {"left": 0, "right": 0} and status["missing"] == {"left": 0, "right": 0}, status
    assert status["dropped_stale"] >= 1 and status["frames"] + status["dropped_stale"] == pairs, status
    assert any("dropped: the model is slower than the camera" in message for message in diagnostics), diagnostics
    assert not any("being lost" in message for message in diagnostics), diagnostics
