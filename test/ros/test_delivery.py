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
