"""The node's health judgement (pipeline/health.py), on a clock the test moves."""

from __future__ import annotations

from stereonet_ros.pipeline.health import ERROR, OK, WARN, HealthMonitor


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def monitor():
    clock = Clock()
    return HealthMonitor(window_s=5.0, clock=clock), clock


def test_frames_flowing_is_ok_with_rates_and_latency():
    health, clock = monitor()
    for _ in range(10):
        health.record("pair")
        health.published(0.2)
        clock.now += 0.5
    report = health.report({"device": "cpu"})
    assert report.level == OK and "frames/s published" in report.message
    assert report.values["input pairs/s"] == "2.00" and report.values["latency median ms"] == "200"
    assert report.values["device"] == "cpu"


def test_inputs_without_outputs_warn_and_a_slow_model_warns():
    health, clock = monitor()
    for _ in range(4):
        health.record("pair")
    report = health.report()
    assert report.level == WARN and "nothing was published" in report.message
    clock.now += 10  # the window forgets
    for _ in range(6):
        health.record("pair")
        health.record("dropped")
    health.published(0.1)
    report = health.report()
    assert report.level == WARN and "6 of 6 pairs" in report.message and "slower than the camera" in report.message


def test_every_pair_failing_is_an_error_naming_the_last_failure():
    health, _ = monitor()
    for _ in range(3):
        health.record("pair")
        health.failed("size_mismatch", "left is 96x64 but right is 80x64")
    report = health.report()
    assert report.level == ERROR and "size_mismatch: left is 96x64" in report.message
    assert report.values["errors: size_mismatch"] == "3"


def test_no_input_and_no_subscriber_are_ok():
    health, _ = monitor()
    assert health.report().level == OK and "no input pairs" in health.report().message
    health.record("pair")
    health.record("unwatched")
    assert health.report().level == OK and "nobody subscribes" in health.report().message
