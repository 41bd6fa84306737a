"""The guide parameter in a running node, as a user sets it over DDS (`ros2 param set`): none ->
sgbm takes effect on the next frame without a model switch, ~/status and /diagnostics say so, and
a value outside its choices is refused with the reason while the node serves on."""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from ros_helpers import (
    CONSTANT_DISPARITY,
    CX_LEFT,
    CX_RIGHT,
    RELIABLE,
    Rig,
    make_image,
    make_info,
    wait_until,
    write_constant_checkpoint,
)
from std_msgs.msg import String

from stereonet_ros.data.sample import load_sample_pair
from stereonet_ros.ros import node_worker
from stereonet_ros.ros.node_status import status_line

WIDTH, HEIGHT = 320, 240  # the bundled 640 x 480 pair, halved: a real textured scene, quick to match


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("weights") / "constant_k3_single.pt")


@pytest.fixture(scope="module")
def chair():
    sample = load_sample_pair()
    return tuple(cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
                 for image in (sample.left, sample.right))


class Reports:
    """The node's ~/status (JSON) and its /diagnostics key-values, the latest of each."""

    def __init__(self, rig: Rig) -> None:
        self.lock, self.status, self.diagnostics = threading.Lock(), {}, {}
        rig.peer.create_subscription(String, "/stereonet_node/status", self._status, 10)
        rig.peer.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, RELIABLE)

    def _status(self, msg) -> None:
        with self.lock:
            self.status = json.loads(msg.data)

    def _diagnostics(self, msg) -> None:
        with self.lock:
            for status in msg.status:
                if status.name.startswith("stereonet_node"):
                    self.diagnostics = {kv.key: kv.value for kv in status.values}

    def latest(self) -> tuple[dict, dict]:
        with self.lock:
            return dict(self.status), dict(self.diagnostics)

    def frames(self) -> tuple[int | None, str | None]:
        """The frames published, as ~/status and /diagnostics last said."""
        status, diagnostics = self.latest()
        return status.get("frames"), diagnostics.get("frames published")


def send_chair(rig: Rig, stamp: int, chair) -> None:
    left, right = chair
    size = {"width": WIDTH, "height": HEIGHT}
    rig.send(stamp, left=make_image(stamp, data=left.tobytes(), **size),
             right=make_image(stamp, frame_id="right_optical", data=right.tobytes(), **size),
             infos=(make_info(stamp, side="left", **size), make_info(stamp, side="right", **size)))


def disparity_of(rig: Rig, index: int) -> np.ndarray:
    return np.frombuffer(rig.out.messages["disparity"][index].image.data, np.float32).reshape(HEIGHT, WIDTH)


def call(future, timeout=20.0):
    """The parameter service's answer (the rig's executor spins the client's node)."""
    assert wait_until(future.done, timeout=timeout), "no answer from the node's parameter service"
    return future.result()


def test_guide_set_to_sgbm_at_run_time_guides_the_next_frame_and_an_unknown_guide_is_refused(context, checkpoint,
                                                                                            chair):
    """Started with guide none, the constant network answers 28 px everywhere; guide sgbm, set over
    the parameter service, puts SGBM's confident pixels (the chair scene's few px) into the next
    frame's disparity with the same predictor (no model switch), and ~/status and /diagnostics name
    the guide, an unguided checkpoint and the matcher's time. guide elas is refused, naming the
    choices, and the node serves on, still guided."""
    rig = Rig(context, checkpoint, guide="none", status_period=0.3)
    try:
        reports = Reports(rig)
        send_chair(rig, 10_000_000_000, chair)
        assert rig.out.wait_for(1)
        np.testing.assert_allclose(disparity_of(rig, 0), CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)
        assert wait_until(lambda: reports.latest()[0].get("frames") == 1)
        status, _ = reports.latest()
        assert (status["guide"], status["hint_aware"], status["matcher_ms_median"]) == ("none", False, None)
        assert "guide" not in status_line(status)
        served = rig.node.predictor

        client = AsyncParameterClient(rig.peer, "/stereonet_node")
        assert client.wait_for_services(timeout_sec=20.0)
        result = call(client.set_parameters([Parameter("guide", value="sgbm")])).results[0]
        assert result.successful, result.reason
        send_chair(rig, 10_100_000_000, chair)
        assert rig.out.wait_for(2)
        unguided, guided = disparity_of(rig, 0), disparity_of(rig, 1)
        assert rig.node.predictor is served and rig.node.switch.thread is None  # no model switch
        changed = np.abs(guided - unguided) > 1.0
        assert changed.mean() > 0.3, changed.mean()  # SGBM is confident on much of the textured scene
        assert np.median(guided[changed]) < CONSTANT_DISPARITY - 10  # its disparities, not the network's
        assert wait_until(lambda: reports.frames() == (2, "2"))  # both report the guided frame
        status, diagnostics = reports.latest()
        assert (status["guide"], status["hint_aware"]) == ("sgbm", False)
        assert status["matcher_ms_median"] > 0, status
        assert f"guide sgbm (matcher {status['matcher_ms_median']:.0f} ms)" in status_line(status)  # the log line
        assert (diagnostics["guide"], diagnostics["hint aware"]) == ("sgbm", "false")
        assert float(diagnostics["matcher median ms"]) > 0, diagnostics

        refused = call(client.set_parameters([Parameter("guide", value="elas")])).results[0]
        assert not refused.successful and "guide" in refused.reason and "none, sgbm" in refused.reason, refused.reason
        answer = call(client.get_parameters(["guide"])).values[0]
        assert answer.string_value == "sgbm" and rig.node.params["guide"] == "sgbm"
        send_chair(rig, 10_200_000_000, chair)
        assert rig.out.wait_for(3)
        np.testing.assert_array_equal(disparity_of(rig, 2), guided)  # served on, guided as before
        assert set(rig.node.status()["errors"]) <= {"missing_camera_info"}  # see test_node.py
    finally:
        rig.close()


def test_matcher_figures_say_off_while_the_guide_is_off_and_start_afresh_when_it_is_on_again(context, checkpoint,
                                                                                             chair):
    """The guide set sgbm -> none over the parameter service: ~/status's matcher_ms_median is null and
    /diagnostics' matcher median says off (not the last guided frame's time), also after an
    unguided frame; none -> sgbm: the figure starts afresh (0.0 until a frame has run the matcher,
    not the old one), then it is that frame's."""
    rig = Rig(context, checkpoint, guide="sgbm", status_period=0.3)
    try:
        reports = Reports(rig)
        client = AsyncParameterClient(rig.peer, "/stereonet_node")
        assert client.wait_for_services(timeout_sec=20.0)

        def reported(guide, frames):
            """The latest (status, diagnostics) once both name ``guide`` after ``frames`` frames."""
            assert wait_until(lambda: reports.frames() == (frames, str(frames))
                              and reports.latest()[0].get("guide") == reports.latest()[1].get("guide") == guide)
            return reports.latest()

        send_chair(rig, 20_000_000_000, chair)
        assert rig.out.wait_for(1)
        status, diagnostics = reported("sgbm", 1)
        assert status["matcher_ms_median"] > 0 and float(diagnostics["matcher median ms"]) > 0, (status, diagnostics)

        assert call(client.set_parameters([Parameter("guide", value="none")])).results[0].successful
        for frames in (1, 2):  # before and after an unguided frame
            status, diagnostics = reported("none", frames)
            assert status["matcher_ms_median"] is None and diagnostics["matcher median ms"] == "off", status
            assert "matcher" not in status_line(status)
            if frames == 1:
                send_chair(rig, 20_100_000_000, chair)
                assert rig.out.wait_for(2)

        assert call(client.set_parameters([Parameter("guide", value="sgbm")])).results[0].successful
        status, diagnostics = reported("sgbm", 2)
        assert (status["matcher_ms_median"], diagnostics["matcher median ms"]) == (0.0, "0.0"), status
        send_chair(rig, 20_200_000_000, chair)
        assert rig.out.wait_for(3)
        status, diagnostics = reported("sgbm", 3)
        assert status["matcher_ms_median"] > 0 and float(diagnostics["matcher median ms"]) > 0, (status, diagnostics)
        assert rig.node.stats.summary()["frames"] == 3
    finally:
        rig.close()


def test_a_failing_matcher_serves_the_networks_answer_counts_and_warns_once_a_period(context, checkpoint, chair,
                                                                                       monkeypatch):
    """The guide's matcher raising cv2.error (as OpenCV does on a bad input): each frame is still
    published, with the network's answer alone (the constant 28 px), ~/status counts the failures
    under matcher_failures and errors, and the node warns once per period, not once per frame."""
    from stereonet_ros.core import guide

    def broken(*args, **kwargs):
        raise cv2.error("OpenCV(4.x) stereosgbm.cpp:1504: error: (-215:Assertion failed) in function 'compute'")
    monkeypatch.setattr(guide, "guide_hints", broken)
    # one throttle period longer than the three frames take on a slow machine (the 2 s default let a
    # second warning through once in CI): the count then says "once a period" without timing luck
    monkeypatch.setattr(node_worker, "ERROR_THROTTLE_S", 60.0)
    rig = Rig(context, checkpoint, guide="sgbm", status_period=0.3)
    try:
        warnings = []
        logger = rig.node.get_logger()
        monkeypatch.setattr(type(logger), "warning", lambda self, message, **kw: warnings.append(message))
        reports = Reports(rig)
        for index in range(3):
            send_chair(rig, 30_000_000_000 + index * 100_000_000, chair)
            assert rig.out.wait_for(index + 1)
            np.testing.assert_allclose(disparity_of(rig, index), CONSTANT_DISPARITY - (CX_LEFT - CX_RIGHT), atol=1e-3)
        assert wait_until(lambda: reports.frames() == (3, "3"))
        status, _ = reports.latest()
        assert status["matcher_failures"] == 3 and status["errors"]["matcher"] == 3, status
        matcher_warnings = [text for text in warnings if "matcher failed" in text]
        assert len(matcher_warnings) == 1 and "served the network's answer" in matcher_warnings[0], warnings
    finally:
        rig.close()


def test_pipelined_frames_match_the_next_frame_while_the_network_runs_this_one(context, checkpoint, chair,
                                                                                 monkeypatch):
    """The GPU way (ros/node_worker.py), forced on here on the CPU: while the network holds frame 1,
    frame 2 arrives, is prepared and its matcher runs (on the preparing thread) before frame 1's
    network returns; frame 2 is then served with those hints (no second match), and both frames
    are what the serial way publishes."""
    from stereonet_ros.core import guide
    from stereonet_ros.ros import node_worker
    events, busy, release = [], threading.Event(), threading.Event()
    matcher = guide.guide_hints

    def counted(*args, **kwargs):
        result = matcher(*args, **kwargs)
        events.append("matched")
        return result
    monkeypatch.setattr(guide, "guide_hints", counted)
    original = node_worker.InferenceWorker.__init__
    monkeypatch.setattr(node_worker.InferenceWorker, "__init__",
                        lambda self, node, pipelined: original(self, node, pipelined=True))
    rig = Rig(context, checkpoint, guide="sgbm", status_period=0.3)
    try:
        assert rig.node.worker.pipelined and len(rig.node.worker._threads) == 2
        infer = rig.node.pipeline.infer

        def held_infer(prepared, **options):
            events.append(("infer", options.get("matched") is not None))
            if not busy.is_set():
                busy.set()
                assert release.wait(timeout=30), "the test never released the worker"
            result = infer(prepared, **options)
            events.append("inferred")
            return result
        rig.node.pipeline.infer = held_infer
        send_chair(rig, 40_000_000_000, chair)
        assert busy.wait(timeout=20), "the first pair never reached the model"
        send_chair(rig, 40_100_000_000, chair)
        assert wait_until(lambda: events.count("matched") == 2), events  # frame 2 matched, frame 1 still held
        held = list(events)
        assert sorted(map(str, held)) == sorted(map(str, ["matched", "matched", ("infer", True)])), held
        release.set()
        assert rig.out.wait_for(2)
        assert events[len(held):] == ["inferred", ("infer", True), "inferred"], events  # frame 2: its early match
        send_chair(rig, 40_200_000_000, chair)
        assert rig.out.wait_for(3)
        np.testing.assert_array_equal(disparity_of(rig, 1), disparity_of(rig, 0))
        np.testing.assert_array_equal(disparity_of(rig, 2), disparity_of(rig, 0))
        assert events.count("matched") == 3  # one match per frame, none twice
    finally:
        rig.close()
