"""The node's health judgement (pipeline/health.py), on a clock the test moves."""

from __future__ import annotations

from stereonet_ros.pipeline.health import ERROR, FIRST_FRAMES, OK, WARN, HealthMonitor, SpeedNote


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


def test_images_lost_on_one_side_warn_with_the_side_the_qos_and_the_fix():
    """More than 10 % of one side's images lost in the window: WARN naming that side, its input QoS
    and the two fixes; under 10 % stays OK. Loss is told from stamp gaps on that side or from the
    other side's images left without a partner, whichever shows more (both are lower bounds)."""
    health, clock = monitor()
    for index in range(20):
        health.received("left")
        if index % 4:  # every fourth right image lost: the left one waits for it in vain
            health.received("right")
            health.record("pair")
            health.published(0.1)
        else:
            health.unpaired("left", 1)
        clock.now += 0.2
    report = health.report(input_qos={"left": "best_effort (auto)", "right": "best_effort (auto)"})
    assert report.level == WARN, report
    assert "right: 5 of 20 (input QoS best_effort (auto))" in report.message and "left:" not in report.message
    assert "publish reliable" in report.message and "FASTRTPS_DEFAULT_PROFILES_FILE=" in report.message
    assert report.values["right images lost"] == "5" and report.values["left images lost"] == "0"
    clock.now += 10  # the window has passed: nothing lost lately
    for _ in range(20):
        health.received("left", missing_before=0)
        health.received("right")
        health.record("pair")
        health.published(0.1)
        clock.now += 0.2
    health.received("left", missing_before=1)  # one of 21: under 10 %
    assert health.report().level == OK


def test_frames_missing_on_both_sides_show_in_stamp_gaps():
    health, clock = monitor()
    for index in range(10):
        for side in ("left", "right"):
            health.received(side, missing_before=1 if index % 3 == 0 else 0)
        health.record("pair")
        health.published(0.1)
        clock.now += 0.3
    report = health.report()
    assert report.level == WARN and "left: 4 of 14" in report.message and "right: 4 of 14" in report.message


def test_speed_note_explains_the_precision_and_reports_the_first_frames_once():
    slow = SpeedNote(precision="fp32", reason="fp32: auto, this CPU has no native bf16", on_cpu=True, native_bf16=False)
    assert "input_scale 0.25 with matcher_scale 0.5" in slow.start_message() and "input_scale 0.5 (" in slow.advice
    lines = [slow.record(seconds) for seconds in (30.0, 0.9, 1.1, 1.0, 1.2, 0.5)]
    assert lines[:FIRST_FRAMES - 1] == [None] * (FIRST_FRAMES - 1) and lines[FIRST_FRAMES] is None
    assert "inference median 1100 ms" in lines[FIRST_FRAMES - 1]  # the compiling first frame does not count
    assert slow.values()[f"first {FIRST_FRAMES} frames inference median ms"] == "1100"
    unused = SpeedNote(precision="fp32", reason="fp32, as set", on_cpu=True, native_bf16=True)
    assert "natively" in unused.advice
    for fine in (SpeedNote(precision="bf16", reason="bf16: auto", on_cpu=True, native_bf16=True),
                 SpeedNote(precision="fp32", reason="fp32, as set", on_cpu=False, native_bf16=False)):
        assert fine.advice == "" and "what helps" not in fine.values()
