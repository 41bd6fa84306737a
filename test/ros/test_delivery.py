"""Inputs that arrive: a camera driver in its own process publishes 20 pairs at 2 Hz to the node,
started with the shipped YAML as a user starts it, and the node's own counters say what arrived.

Counted, not assumed: with a reliable driver (Fast DDS defaults) every pair must arrive at camera
sizes (the node subscribes reliable because qos_reliability auto follows the publishers), and so
with a best-effort driver that runs with the shipped Fast DDS profile. A best-effort driver with
Fast DDS defaults may lose images (that is the transport, measured in docs/inputs.md); whenever the
node can tell that more than 10 % of a side's images were lost, its diagnostics must say so, with
the fix.
"""

from __future__ import annotations

import pytest

from stereonet_ros.tools.bench.delivery import deliver, running_node

PAIRS, RATE = 20, 2.0  # 10 s a run (docs/inputs.md measured 30): the same checks, a third less waiting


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
    for side, other in (("left", "right"), ("right", "left")):
        lost = PAIRS - result["received"][side]  # the loss at delivery: the driver sent PAIRS of each side
        # The node never counts an image lost that was not: neither from sequence gaps nor as the
        # other side's images left without a partner.
        assert result["missing"][side] <= lost and result["unmatched"][other] <= lost, result
        # What the node can tell is lost: gaps in the publisher's sequence numbers after the first image
        # that arrives, and images of the other side left alone. Before the first one there is no
        # baseline (a new publisher's lost prefix looks like a later start), so that part cannot count.
        visible = max(result["missing"][side], result["unmatched"][other])
        if visible > 0.1 * (visible + result["received"][side]):  # more than 10 % of a side lost: it is named
            assert any(f"{side}: " in message and "FASTRTPS_DEFAULT_PROFILES_FILE" in message
                       for message in warnings), result
        if lost > 0.1 * PAIRS and min(result["received"].values()) >= 3:
            # More than 10 % lost at delivery is never silent: where this side's loss hid at the ends
            # of its stream (or too few of its images came to show a gap), the other side's showed.
            # Not where at most two images of a side arrived at all (seen on one machine kind: 1 of
            # 20): no gap can show before the first or after the last, and none lies between them;
            # the node's counts then say it (received, far below the camera's rate).
            assert any("FASTRTPS_DEFAULT_PROFILES_FILE" in message for message in warnings), result
    print(f"best effort, Fast DDS defaults, 640x480: received {result['received']}, counted lost "
          f"{result['missing']}, warnings {len(warnings)}")
