"""Online adaptation knows when to stop, and what it costs the node, over real DDS with a real
spawned worker: the worker takes its core from inference and gives it back when its budget is
spent or when it stops improving; a worker killed more often than the restart limit leaves
`failed` with an ERROR; a node killed while it writes adapted weights restarts serving the last
complete file."""

from __future__ import annotations

import os
import pathlib
import queue
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rclpy.parameter import Parameter
from ros_helpers import (
    CONSTANT_DISPARITY,
    CX_LEFT,
    CX_RIGHT,
    Driver,
    Rig,
    ended,
    wait_until,
    write_constant_checkpoint,
)
from test_adapt_node import FAST, Watcher, _alive, feed_until, restarted_disparity, scene, send_scene

from stereonet_ros.adaptation.worker import MAX_RESTARTS
from stereonet_ros.core.checkpoint import CheckpointError, load_checkpoint
from stereonet_ros.core.predictor import StereoPredictor

ERROR, WARN = bytes([2]), bytes([1])


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return write_constant_checkpoint(tmp_path_factory.mktemp("weights") / "constant_k3_single.pt")


def test_the_worker_takes_a_core_from_inference_and_gives_it_back_when_its_budget_is_spent(context, checkpoint,
                                                                                          tmp_path):
    # A 36 s budget, counted from adapt: true (the worker's start-up included): on a busy 2-core CI
    # machine the spawned worker took 19 s to its first step, so 21 s left the adapting state
    # nearly unobservable.
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(tmp_path / "adapted.pt"), adapt_minutes=0.6,
              adapt_patience=0, status_period=0.2, precision="fp32", **FAST)
    try:
        watcher = Watcher(rig)
        cores = rig.node.threads.cores
        assert feed_until(rig, lambda: rig.node.adaptation_status().get("state") == "adapting", timeout=60)
        # The frame after adapting began ran on every core but the worker's (one thread).
        assert feed_until(rig, lambda: rig.node.status()["inference_threads"] == max(1, cores - 1), timeout=20)
        assert rig.node.adaptation_status()["worker_pid"] is not None
        worker = rig.node.adaptation.pid
        # The budget ends it: adapt goes back to false, the worker is gone, inference has every core again.
        assert feed_until(rig, lambda: rig.node.adaptation_status()["state"] == "budget", timeout=90), \
            rig.node.adaptation_status()
        assert wait_until(lambda: rig.node.get_parameter("adapt").value is False, timeout=10)
        assert wait_until(lambda: not _alive(worker), timeout=20), "the finished worker is still running"
        assert feed_until(rig, lambda: rig.node.status()["inference_threads"] == cores, timeout=20)
        status = rig.node.adaptation_status()
        assert status["state"] == "budget" and "budget" in status["why"] and not status["enabled"]
        summary = lambda: [value.value for entry in watcher.diagnostics for value in entry.values  # noqa: E731
                           if value.key == "adaptation"]
        assert wait_until(lambda: any(text.startswith("budget: ") for text in summary()), timeout=10), summary()[-3:]
        # adapt may be set again: a fresh budget, from what is served
        assert rig.node.set_parameters([Parameter("adapt", value=True)])[0].successful
        assert wait_until(lambda: rig.node.adaptation_status()["state"] in ("collecting", "adapting"), timeout=20)
    finally:
        rig.close()


def test_the_worker_ends_as_converged_once_evaluations_stop_finding_better_weights(context, checkpoint, tmp_path):
    output = tmp_path / "adapted.pt"
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(output), adapt_patience=2, status_period=0.2,
              precision="fp32", **FAST)
    try:
        assert feed_until(rig, lambda: rig.node.adaptation_status()["state"] == "converged", timeout=300), \
            rig.node.adaptation_status()
        assert wait_until(lambda: rig.node.get_parameter("adapt").value is False, timeout=10)
        status = rig.node.adaptation_status()
        assert "2 evaluations in a row" in status["why"]
        # what it last handed back was switched in before it ended: the served weights are the file's
        if status["switches"]:
            assert rig.node.status()["weights"] == str(output)
            load_checkpoint(output, expected={"k": 3, "refinement_levels": 1})
    finally:
        rig.close()


def test_a_worker_killed_more_often_than_the_restart_limit_leaves_failed_with_an_error(context, checkpoint, tmp_path):
    rig = Rig(context, checkpoint, adapt=True, adapt_output=str(tmp_path / "adapted.pt"), status_period=0.2,
              **{**FAST, "adapt_evaluate_every": 100000})
    try:
        watcher = Watcher(rig)
        for kill in range(MAX_RESTARTS + 1):
            assert wait_until(lambda: rig.node.adaptation is not None and rig.node.adaptation.pid is not None,
                              timeout=20)
            os.kill(rig.node.adaptation.pid, signal.SIGKILL)
            assert wait_until(lambda: rig.node.adaptation_status()["restarts"] == min(kill + 1, MAX_RESTARTS)
                              and (kill < MAX_RESTARTS or rig.node.adaptation_status()["state"] == "failed"),
                              timeout=20), rig.node.adaptation_status()
        assert wait_until(lambda: any(s.level == ERROR and "not restarted" in s.message for s in watcher.diagnostics),
                          timeout=10)
        # the node serves on with its last good weights
        before = rig.out.count()
        send_scene(rig, 1_700_000_000_000_000_000, 1)
        assert rig.out.wait_for(before + 1)
        assert rig.node.status()["weights"] == str(checkpoint)
    finally:
        rig.close()


# stereonet_node with the second write of adapted weights caught in the middle: the first file
# torch.save writes for the node's second save_checkpoint call gets half its bytes, the node says
# so on stdout, and that write blocks until the process is killed. Everything else is the real
# node and checkpoint writer; the worker (a spawned process) is untouched.
SLOW_SECOND_WRITE = """
import io, sys, threading, torch
from stereonet_ros.ros import node_adaptation as adaptation
real_torch_save, real_save_checkpoint, calls, state = torch.save, adaptation.save_checkpoint, [], threading.local()
def save_checkpoint(*args, **kwargs):
    calls.append(args[0])
    state.call = len(calls)
    try:
        return real_save_checkpoint(*args, **kwargs)
    finally:
        state.call = 0
def torch_save(payload, target, *args, **kwargs):
    if getattr(state, "call", 0) != 2:
        return real_torch_save(payload, target, *args, **kwargs)
    data = io.BytesIO()
    real_torch_save(payload, data, *args, **kwargs)
    with open(target, "wb") as handle:
        handle.write(data.getvalue()[: len(data.getvalue()) // 2])
        handle.flush()
        print(f"test: half written: {target}", flush=True)
        threading.Event().wait()
torch.save, adaptation.save_checkpoint = torch_save, save_checkpoint
from stereonet_ros.ros.node import main
sys.exit(main(sys.argv[1:]))
"""


def _node_process(checkpoint: pathlib.Path, output: pathlib.Path, **params) -> tuple[subprocess.Popen, queue.Queue]:
    values = {"k": 3, "refinement_levels": 1, "max_disparity": 63, "weights": str(checkpoint), "device": "cpu",
              "compile": False, "precision": "fp32", "qos_reliability": "reliable", "adapt_output": str(output),
              **FAST, **params}
    arguments = [item for name, value in values.items()
                 for item in ("-p", f"{name}:={str(value).lower() if isinstance(value, bool) else value}")]
    process = subprocess.Popen([sys.executable, "-c", SLOW_SECOND_WRITE, "--ros-args", *arguments],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy())
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in process.stdout], daemon=True).start()
    return process, lines


def _wait_for_line(lines: queue.Queue, text: str, *, driver: Driver, timeout: float) -> str:
    """Feed scenes until the node prints a line containing ``text``; that line."""
    stamp, seed, seen = 1_700_000_000_000_000_000, 0, []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        driver.send(stamp, views=scene(seed % 6))
        stamp, seed = stamp + 100_000_000, seed + 1
        try:
            while True:
                line = lines.get(timeout=0.3)
                seen.append(line)
                if text in line:
                    return line
        except queue.Empty:
            pass
    raise AssertionError(f"the node never said {text!r}; last lines: {seen[-10:]}")


def test_a_node_killed_while_writing_adapted_weights_restarts_serving_the_last_complete_file(context, checkpoint,
                                                                                            tmp_path):
    """SIGKILL while the second switch writes adapt_output, half of it on disk: the checkpoint
    writer writes a temporary file and renames it over the old one only once it is complete, so
    adapt_output is still the first switch's file, byte for byte, and the restarted node serves it."""
    output = tmp_path / "adapted.pt"
    driver = Driver(context)
    try:
        process, lines = _node_process(checkpoint, output, adapt=True)
        with ended(process):
            assert wait_until(lambda: driver.pubs["left/image_rect"].get_subscription_count() > 0, timeout=60)
            _wait_for_line(lines, "switched to adapted weights", driver=driver, timeout=240)
            first = output.read_bytes()
            torn = pathlib.Path(_wait_for_line(lines, "test: half written: ", driver=driver, timeout=240)
                                .split("test: half written: ")[1].strip())
            assert process.poll() is None and torn.is_file() and output.read_bytes() == first
            process.kill()
            process.wait(timeout=20)
    finally:
        driver.close()
    # the torn write is left where it was killed, under its temporary name, and refused as a checkpoint
    assert 0 < torn.stat().st_size < len(first) and torn.parent == output.parent
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        load_checkpoint(torn)
    assert output.read_bytes() == first
    written = load_checkpoint(output, expected={"k": 3, "refinement_levels": 1})
    assert written.metadata["adaptation"]["online"]
    offline = StereoPredictor.from_checkpoint(output, device="cpu").predict(*scene(3)).disparity
    assert np.abs(offline - CONSTANT_DISPARITY).max() > 1e-2, "the first switch's weights are still the constant"
    served = restarted_disparity(context, checkpoint, output, seed=3)
    np.testing.assert_allclose(served, offline - (CX_LEFT - CX_RIGHT), atol=1e-4)


def test_the_hour_long_measurement_watches_memory_handoff_files_and_rewrites(tmp_path):
    """`stereonet_bench online-adapt`'s per-minute watch: resident memory from /proc, the hand-off
    files the status counts, and a rewrite counted each time adapt_output's file changes."""
    from stereonet_ros.tools.bench.online_adapt import Health, _rss_mb
    assert _rss_mb(os.getpid()) > 10 and _rss_mb(None) is None and _rss_mb(2 ** 22 + 12345) is None
    output = tmp_path / "adapted.pt"
    health = Health(output)
    status = {"adaptation": {"worker_pid": os.getpid(), "handoff_files": 0, "switches": 1, "steps": 50,
                             "state": "adapting"}, "frames": 1, "fps": 1.0, "inference_ms_median": 1.0}
    health.watch(os.getpid(), status, 30.0)  # no file yet, not a minute yet
    output.write_bytes(b"one")
    health.watch(os.getpid(), status, 61.0)
    os.utime(output, ns=(1, 2))
    health.watch(os.getpid(), status, 65.0)
    health.watch(os.getpid(), status, 121.0)
    assert [sample["minute"] for sample in health.minutes] == [1.0, 2.0]
    assert [sample["output_rewrites"] for sample in health.minutes] == [1, 2]
    assert health.minutes[0]["node_rss_mb"] > 10 and health.minutes[0]["handoff_files"] == 0
