"""Online adaptation's ROS-free parts: the frame reservoir, the worker's loop (in this process, fed
through plain queues), the worker precision, adapt_output's path and the writability check."""

from __future__ import annotations

import os
import pathlib
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time

import cv2
import numpy as np
import pytest
import torch
from ros_helpers import CONSTANT_D, write_constant_checkpoint

from stereonet_ros.adaptation import worker as adapt_worker
from stereonet_ros.adaptation.reservoir import FrameReservoir
from stereonet_ros.adaptation.worker import MIN_SWITCH_GAIN, OnlineWorker, Progress, WorkerSettings
from stereonet_ros.core.checkpoint import load_checkpoint
from stereonet_ros.data.synthetic import SceneConfig, generate_pair
from stereonet_ros.pipeline import parameters
from stereonet_ros.pipeline.health import ERROR, OK, WARN, HealthMonitor


def noise(seed: int, shape=(48, 64, 3), dtype=np.uint8) -> np.ndarray:
    """A view of its own: random pixels of one seed (thumbnails of two seeds differ by ~1.1)."""
    info = np.iinfo(dtype)
    return np.random.default_rng(seed).integers(0, info.max, shape, dtype=dtype, endpoint=True)


def test_a_view_too_alike_a_kept_one_is_skipped_and_distinct_views_are_kept():
    reservoir = FrameReservoir(8)
    first = noise(0)
    assert reservoir.offer(first, first) is not None
    # the same view with sensor noise and a brighter exposure: one view, not kept twice
    noisy = np.clip(first.astype(int) + np.random.default_rng(1).normal(0, 4, first.shape), 0, 255).astype(np.uint8)
    assert reservoir.offer(noisy, noisy) is None
    assert reservoir.offer((first * 0.8).astype(np.uint8), first) is None
    assert reservoir.too_alike == 2 and len(reservoir.frames) == 1
    assert reservoir.offer(noise(2), noise(3)) is not None and len(reservoir.frames) == 2


def test_one_slot_in_four_is_held_back_and_a_view_is_never_in_both_roles():
    reservoir = FrameReservoir(12)
    kept = [reservoir.offer(noise(seed), noise(seed + 1000)) for seed in range(12)]
    assert [frame.slot for frame in kept] == list(range(12))
    assert [frame.slot for frame in kept if frame.held] == [2, 6, 10]
    assert reservoir.held_count == 3
    # a held-back view offered again is too alike itself: it cannot also enter a training slot
    assert reservoir.offer(kept[2].left, kept[2].right) is None


def test_the_reservoir_stays_bounded_and_spread_over_the_whole_run():
    reservoir = FrameReservoir(8, seed=0)
    arrivals = {}
    for seed in range(200):
        frame = reservoir.offer(noise(seed), noise(seed))
        if frame is not None:
            arrivals[frame.slot] = seed
    assert len(reservoir.frames) == 8 and reservoir.views_seen == 200
    kept = sorted(arrivals.values())
    assert kept[-1] >= 100, f"only early views kept: {kept}"  # reservoir sampling: late views get in too
    assert reservoir.held_count == 2


class ChosenSlots:
    """Stands in for the reservoir's generator: the replacement slots a test wants, in order."""

    def __init__(self, *slots: int) -> None:
        self.slots = list(slots)

    def integers(self, high: int) -> int:
        return self.slots.pop(0)


def test_a_view_evicted_from_training_cannot_come_back_held_back():
    reservoir = FrameReservoir(4)
    for seed in range(4):
        reservoir.offer(noise(seed), noise(seed))
    reservoir.rng = ChosenSlots(0, 2, 2)
    trained = reservoir.frames[0]
    assert reservoir.offer(noise(10), noise(10)).slot == 0  # slot 0's view leaves training
    assert reservoir.offer(trained.left, trained.right) is None  # and would come back into held-back slot 2
    assert reservoir.frames[2].held and reservoir.offer(noise(11), noise(11)).slot == 2  # a new view may


def test_frames_are_kept_as_the_network_sees_them():
    reservoir = FrameReservoir(4)
    bgr = noise(5, (40, 60, 3))
    frame = reservoir.offer(bgr, bgr, color_order="bgr", input_scale=0.5)
    assert frame.left.shape == (20, 30, 3) and frame.left.dtype == np.uint8
    small = reservoir.offer(noise(6, (40, 60), np.uint16), noise(7, (40, 60), np.uint16))
    assert small.left.shape == (40, 60, 3) and small.left.dtype == np.uint8
    np.testing.assert_array_equal(small.left[..., 0], small.left[..., 2])  # grey repeated
    expected = cv2.resize(bgr, (30, 20), interpolation=cv2.INTER_AREA)[..., ::-1]
    np.testing.assert_array_equal(frame.left, expected)  # BGR reordered to RGB after the same area resize


def test_too_small_a_reservoir_is_refused():
    with pytest.raises(ValueError, match="at least 4"):
        FrameReservoir(3)


def test_worker_precision_is_bf16_only_where_the_cpu_has_it(monkeypatch):
    monkeypatch.setattr(adapt_worker, "native_bf16_cpu", lambda: False)
    assert adapt_worker.training_precision("auto", torch.device("cpu")) == "fp32"
    monkeypatch.setattr(adapt_worker, "native_bf16_cpu", lambda: True)
    assert adapt_worker.training_precision("auto", torch.device("cpu")) == "bf16"
    assert adapt_worker.training_precision("fp32", torch.device("cpu")) == "fp32"


def test_the_stop_rule_counts_small_gains_that_add_up_but_not_a_slow_drift():
    """Hand-backs need 0.5 %, progress 2 % since the last progress: gains of 1 % an evaluation
    reset the count every third one (0.99^3 < 0.98), 0.5 % every fifth; a 0.1 % drift never does."""
    for step, resets_every in ((0.01, 3), (0.005, 5), (0.001, None)):
        progress, epe, counts = Progress(), 2.0, []
        for _ in range(8):
            served, epe = epe, epe * (1 - step)
            progress.update(epe, served=served)
            counts.append(progress.without_gain)
        if resets_every is None:
            assert counts == list(range(1, 9))
        else:
            assert counts == [(index + 1) % resets_every for index in range(8)], (step, counts)


def scene(seed: int):
    pair = generate_pair(seed, SceneConfig(height=64, width=96, max_disparity=24))
    return pair.left, pair.right


def test_the_worker_waits_for_frames_then_hands_back_only_better_weights(tmp_path):
    """The worker's loop in this process: with too few frames it waits (and says so); fed frames,
    every weights it hands back beat the served ones by MIN_SWITCH_GAIN on the same held-back frames;
    its labels are one per slot, so replacing slots keeps them bounded."""
    checkpoint = write_constant_checkpoint(tmp_path / "constant.pt")
    inbox, outbox = queue.Queue(), queue.Queue()
    worker = OnlineWorker(WorkerSettings(weights=str(checkpoint), max_disparity=CONSTANT_D, evaluate_every=4,
                                         handoff_dir=str(tmp_path)), inbox, outbox, device=torch.device("cpu"))
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    left, right = scene(0)
    inbox.put(("frame", 0, False, left, right))
    status = _next(outbox, "status", timeout=30)
    assert status["worker"] == "waiting" and status["frames_adapted_on"] == 1
    for slot in range(1, 10):  # slots 0..4 only: later frames replace earlier ones
        left, right = scene(slot)
        inbox.put(("frame", slot % 5, slot % 5 == 2, left, right))
    handed = [_next(outbox, "weights", timeout=120) for _ in range(2)]
    inbox.put(("stop",))
    thread.join(timeout=60)
    assert not thread.is_alive()
    for path, report in handed:
        assert report["held_back_after"]["teacher_epe_px"] <= (1 - MIN_SWITCH_GAIN) * report["held_back_before"][
            "teacher_epe_px"]
        state = load_checkpoint(path).state_dict  # weights go through a file: the messages stay small
        assert pathlib.Path(path).parent == tmp_path and set(state) == set(worker.adaptation.model.state_dict())
    assert len(worker.frames) <= 5 and sorted(worker.frames) == [0, 1, 2, 3, 4]


def _next(outbox: queue.Queue, kind: str, *, timeout: float):
    """The next message of ``kind`` (others are skipped): its payload."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            message = outbox.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            break
        if message[0] == kind:
            return message[1] if kind == "status" else message[1:]
        assert message[0] != "failed", message
    raise AssertionError(f"no {kind} message in {timeout} s")


def test_default_adapt_output_is_per_node_and_variant_under_ros_home(tmp_path):
    path = parameters.default_adapt_output("/robot/stereo/stereonet_node", "k3_multi",
                                           environ={"ROS_HOME": str(tmp_path)})
    assert path == tmp_path / "stereonet_ros" / "robot_stereo_stereonet_node_k3_multi.pt"
    home = parameters.default_adapt_output("/stereonet_node", "k4_single", environ={})
    assert home == pathlib.Path.home() / ".ros" / "stereonet_ros" / "stereonet_node_k4_single.pt"
    values = {"adapt_output": "", "k": 4, "refinement_levels": 1}
    assert parameters.adapt_output_path(values, "/stereonet_node").name == "stereonet_node_k4_single.pt"


def test_unwritable_adapt_output_is_told_with_the_reason(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert "cannot write" in parameters.unwritable_reason(blocker / "adapted.pt")
    assert "is a folder" in parameters.unwritable_reason(tmp_path)
    fresh = tmp_path / "new" / "folder" / "adapted.pt"
    assert parameters.unwritable_reason(fresh) == "" and fresh.parent.is_dir() and not fresh.exists()
    assert list(fresh.parent.iterdir()) == [], "the probe left a file behind"


def test_adapt_parameters_are_node_only():
    node_only = {spec.name for spec in parameters.PARAMETERS if spec.node_only}
    assert {"adapt", "adapt_output", "adapt_frames", "adapt_threads", "adapt_precision", "qos_depth"} <= node_only
    assert parameters.NODE_ONLY_PARAMETERS == tuple(spec.name for spec in parameters.PARAMETERS if spec.node_only)


def test_a_standing_fault_is_an_error_until_cleared():
    health = HealthMonitor(window_s=1.0)
    health.error("adaptation_output", "adapt refused at start: cannot write /x")
    report = health.report()
    assert report.level == ERROR and "adapt refused" in report.message
    health.warn("adaptation", "worker ended")
    assert health.report().level == ERROR
    health.clear("adaptation_output")
    assert health.report().level == WARN
    health.clear("adaptation")
    assert health.report().level == OK


def _supervisor_process(tmp_path: pathlib.Path) -> tuple[subprocess.Popen, pathlib.Path]:
    """A process that makes an AdaptationSupervisor (its hand-off folder under ``tmp_path``) and
    waits; returns it and the folder it made."""
    process = subprocess.Popen(
        [sys.executable, "-c", "import time; from stereonet_ros.adaptation.worker import AdaptationSupervisor; "
         "print(AdaptationSupervisor(lambda: None, capacity=8).handoff_dir, flush=True); time.sleep(300)"],
        env={**os.environ, "TMPDIR": str(tmp_path)}, stdout=subprocess.PIPE, text=True)
    return process, pathlib.Path(process.stdout.readline().strip())


def test_hand_off_folders_of_killed_nodes_are_removed_at_start_and_live_ones_kept(tmp_path, monkeypatch):
    """A SIGKILLed node never runs stop(): the next supervisor removes its stereonet_adapt_<pid>_*
    folder, but not that of a node still running, nor folders it cannot tell the owner of."""
    killed, live = _supervisor_process(tmp_path), _supervisor_process(tmp_path)
    try:
        (killed[1] / "handed_1.pt").write_bytes(b"weights")
        killed[0].send_signal(signal.SIGKILL)
        killed[0].wait(timeout=30)
        unnamed = tmp_path / "stereonet_adapt_abc"  # an older node's folder: no pid to check
        unnamed.mkdir()
        assert killed[1].is_dir() and live[1].is_dir() and live[1].name.startswith(f"stereonet_adapt_{live[0].pid}_")
        monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
        supervisor = adapt_worker.AdaptationSupervisor(lambda: None, capacity=8)
        assert not killed[1].exists() and live[1].is_dir() and unnamed.is_dir()
        assert supervisor.handoff_dir.parent == tmp_path and supervisor.handoff_dir.is_dir()
        supervisor.stop()
        assert not supervisor.handoff_dir.exists()
    finally:
        for process, _ in (killed, live):
            process.kill()
            process.wait(timeout=30)
            process.stdout.close()
