"""A camera faster than the model, over real DDS: the node as its own process (its own module, so
no other node of the same name runs meanwhile), a driver process sending faster than it works."""

from __future__ import annotations

from stereonet_ros.tools.bench.delivery import deliver, running_node


def test_a_camera_faster_than_the_model_costs_whole_pairs_counted_as_dropped(tmp_path):
    """The node computing (a subscriber on disparity, the default variant without compilation)
    fed 30 pairs at 15 Hz, faster than it can work on any CPU it runs on: every image of both sides
    arrives and the pairs it has no time for are dropped whole in its one-pair mailbox, counted as
    dropped (the diagnostics say so), never as lost input. The driver runs with the shipped Fast
    DDS profile: with Fast DDS defaults a driver whose 640x480 images go over UDP fragments lost
    1-5 of 200 left images to a node keeping both cores busy, reliable or not (docs/inputs.md)."""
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
