"""Online adaptation in the node (`adapt: true`) over real DDS, with a real spawned worker: weights
switched and written, read back by a restarted node, refusals, a killed worker survived."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from ros_helpers import RELIABLE, Rig, make_image, wait_until, write_constant_checkpoint
from std_msgs.msg import String

from stereonet_ros.adaptation.worker import MIN_SWITCH_GAIN
from stereonet_ros.core.checkpoint import load_checkpoint
from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.synthetic import SceneConfig, generate_pair

WIDTH, HEIGHT = 96, 64
# A tiny reservoir and evaluations every few steps: the constant network is far from the teacher's
# labels, so a few steps on textured scenes already beat it on the held-back frame.
FAST = {"adapt_frames": 6, "adapt_evaluate_every": 5, "adapt_switch_period": 1.0}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("weights") / "constant_k3_single.pt")


def scene(seed: int):
    """A textured synthetic pair of WIDTH x HEIGHT as rgb8 messages' data (distinct views per seed)."""
    pair = generate_pair(seed, SceneConfig(height=HEIGHT, width=WIDTH, max_disparity=24))
    return pair.left, pair.right


def send_scene(rig: Rig, stamp: int, seed: int) -> None:
    left, right = scene(seed)
    rig.send(stamp, left=make_image(stamp, encoding="rgb8", data=left.tobytes()),
             right=make_image(stamp, encoding="rgb8", frame_id="right_optical", data=right.tobytes()))


class Watcher:
    """The node's ~/status and /diagnostics as they arrive."""

    def __init__(self, rig: Rig) -> None:
        self.status, self.diagnostics = None, []
        rig.peer.create_subscription(String, "/stereonet_node/status", self._status, 10)
        rig.peer.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, RELIABLE)

    def _status(self, msg) -> None:
        self.status = json.loads(msg.data)

    def _diagnostics(self, msg) -> None:
        self.diagnostics.extend(msg.status)

    def adaptation(self) -> dict:
        return (self.status or {}).get("adaptation", {})


def feed_until(rig: Rig, predicate, *, timeout: float, first_seed: int = 0) -> bool:
    """Send distinct scenes, one after each published disparity, until ``predicate()`` holds."""
    stamp, seed = 1_700_000_000_000_000_000, first_seed

    def step() -> bool:
        nonlocal stamp, seed
        if predicate():
            return True
        before = rig.out.count()
        send_scene(rig, stamp, seed % 6)
        rig.out.wait_for(before + 1, timeout=10.0)
        stamp, seed = stamp + 100_000_000, seed + 1
        return predicate()
    return wait_until(step, timeout=timeout)


def test_adaptation_switches_to_better_weights_writes_them_and_a_restarted_node_serves_them(context, checkpoint,
                                                                                           tmp_path):
    output = tmp_path / "camera" / "adapted.pt"  # its folder is made
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(output), status_period=0.2, precision="fp32", **FAST)
    try:
        watcher = Watcher(rig)
        assert wait_until(lambda: watcher.adaptation().get("state") in ("collecting", "adapting"), timeout=20)
        assert feed_until(rig, lambda: rig.node.adaptation_status()["switches"] >= 1, timeout=240), \
            rig.node.adaptation_status()
        status = rig.node.adaptation_status()
        assert status["state"] == "adapting" and status["frames"] >= 4 and status["held_back"] >= 1
        assert rig.node.status()["weights"] == str(output) and rig.node.weights_source == "adapted online"
        switch = status["last_switch"]
        assert switch["held_back_after"] <= (1 - MIN_SWITCH_GAIN) * switch["held_back_before"]
        written = load_checkpoint(output, expected={"k": 3, "refinement_levels": 1})
        block = written.metadata["adaptation"]
        assert block["online"] and block["node"] == "/stereonet_node" and block["started_from"] == str(checkpoint)
        assert block["after"]["teacher_epe_px"] <= (1 - MIN_SWITCH_GAIN) * block["before"]["teacher_epe_px"]
        assert "adapted online" in written.metadata["data"]
        summary = lambda: [value.value for entry in watcher.diagnostics for value in entry.values  # noqa: E731
                           if value.key == "adaptation"]
        assert wait_until(lambda: any(text.startswith("adapting: ") and "switch(es), last" in text
                                      for text in summary()), timeout=10), summary()[-3:]

        # adapt off: the worker stops, the adapted weights keep serving (and equal the file's)
        assert rig.node.set_parameters([Parameter("adapt", value=False)])[0].successful
        assert wait_until(lambda: rig.node.adaptation_status()["state"] == "off", timeout=10)
        assert rig.node.status()["weights"] == str(output)
        stamp = 1_800_000_000_000_000_000
        before = rig.out.count()
        send_scene(rig, stamp, 9)
        assert rig.out.wait_for(before + 1)
        served = np.frombuffer(rig.out.messages["disparity"][-1].image.data, np.float32).reshape(HEIGHT, WIDTH)
    finally:
        rig.close()
    offline = StereoPredictor.from_checkpoint(output, device="cpu").predict(*scene(9)).disparity
    offset = 50.0 - 46.0  # ros_helpers' CX_LEFT - CX_RIGHT: the message's disparity is in rectified coordinates
    np.testing.assert_allclose(served, offline - offset, atol=1e-4)
    # The first switch may come after a few steps: the output has moved off the constant, not far.
    assert np.abs(offline - 28.0).max() > 1e-2, "the adapted network still outputs the constant"

    # A restarted node with the same adapt_output and no weights serves the adapted file.
    np.testing.assert_allclose(restarted_disparity(context, checkpoint, output, seed=9), served, atol=1e-4)


def restarted_disparity(context, checkpoint, output, *, seed: int) -> np.ndarray:
    """A node started anew with ``output`` as adapt_output and no weights: it serves that file
    (said in its status); its disparity of scene ``seed``."""
    restarted = Rig(context, checkpoint, weights="", adapt_output=str(output), precision="fp32")
    try:
        assert restarted.node.weights_source == "adapt_output"
        assert restarted.node.status()["weights"] == str(output)
        before = restarted.out.count()
        send_scene(restarted, 1_900_000_000_000_000_000, seed)
        assert restarted.out.wait_for(before + 1)
        return np.frombuffer(restarted.out.messages["disparity"][-1].image.data, np.float32).reshape(HEIGHT, WIDTH)
    finally:
        restarted.close()


def test_an_adapt_output_of_another_variant_is_refused_and_the_shipped_weights_serve(context, checkpoint, tmp_path):
    other = write_constant_checkpoint(tmp_path / "k3_multi.pt", levels=3)
    rig = Rig(context, checkpoint, weights="", adapt_output=str(other), max_disparity=192)
    try:
        assert rig.node.weights_source == "shipped"
        assert "refused" in rig.node.adapt_output_refused and "refinement_levels" in rig.node.adapt_output_refused
        assert rig.node.status()["weights"].endswith("stereonet_k3_single.pt")
        assert rig.node.status()["adapt_output_refused"] == rig.node.adapt_output_refused
    finally:
        rig.close()


def test_an_unwritable_adapt_output_refuses_adapt_at_start_and_at_run_time(context, checkpoint, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    unwritable = blocker / "adapted.pt"
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(unwritable))
    try:
        watcher = Watcher(rig)
        assert rig.node.get_parameter("adapt").value is False and rig.node.adaptation is None
        assert "adapt refused at start" in rig.node.adaptation_status()["error"]
        assert wait_until(lambda: any(s.level == bytes([2]) and "adapt refused" in s.message
                                      for s in watcher.diagnostics), timeout=10)
        refused = rig.node.set_parameters([Parameter("adapt", value=True)])[0]
        assert not refused.successful and "adapt cannot be switched on" in refused.reason
        assert str(blocker) in refused.reason and rig.node.adaptation is None
    finally:
        rig.close()


def test_a_killed_worker_is_survived_and_changing_the_weights_stops_adaptation(context, checkpoint, tmp_path):
    output = tmp_path / "adapted.pt"
    # No evaluation, so no switch holds the model-switch lock when the weights are changed below.
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(output), **{**FAST, "adapt_evaluate_every": 100000})
    try:
        watcher = Watcher(rig)
        first = rig.node.adaptation.pid
        assert feed_until(rig, lambda: rig.node.adaptation_status().get("steps", 0) > 0, timeout=120)
        os.kill(first, signal.SIGKILL)
        assert wait_until(lambda: rig.node.adaptation_status()["restarts"] == 1, timeout=20)
        assert rig.node.adaptation.pid not in (None, first)
        assert wait_until(lambda: any(s.level == bytes([1]) and "killed by SIGKILL" in s.message
                                      for s in watcher.diagnostics), timeout=10)
        # the node serves on, and the new worker got the reservoir's frames back: it adapts again
        assert feed_until(rig, lambda: rig.node.adaptation_status().get("worker_pid") not in (None, first)
                          and rig.node.adaptation_status().get("state") == "adapting", timeout=120)

        other = write_constant_checkpoint(tmp_path / "other.pt")
        worker = rig.node.adaptation.pid
        assert rig.node.set_parameters([Parameter("weights", value=str(other))])[0].successful
        assert wait_until(lambda: rig.node.get_parameter("adapt").value is False
                          and rig.node.status()["weights"] == str(other), timeout=30)
        assert rig.node.adaptation_status()["state"] == "off"
        assert wait_until(lambda: not _alive(worker), timeout=20), "the stopped worker is still running"
    finally:
        rig.close()
    assert not output.exists(), "no evaluation, no switch: nothing was written"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as handle:  # a zombie has ended
        return handle.read().split(")")[-1].split()[0] != "Z"

