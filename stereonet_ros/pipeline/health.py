"""How the node is doing, in the terms of diagnostic_msgs: OK, WARN or ERROR with a message a
person can act on, judged over a sliding window of recent events. ROS-free: the node feeds the
events and turns the report into a DiagnosticArray.

Levels (window = the node's status_period):
* ERROR: pairs arrived and every one of them failed (bad images, inference errors...), or a
  standing fault was raised (error(): adapt asked for with an adapt_output it cannot write).
* WARN: pairs arrived but nothing was published; more than LOSS_WARN_FRACTION of one side's images
  were lost on the way (told from gaps in its stamps, or from the other side's images left without
  a partner), naming the side, the input QoS and the fix; or more than half of the pairs were
  dropped because the model is slower than the camera; or a standing condition was raised (warn():
  input that does not look rectified).
* OK: otherwise, including no input at all and no subscriber (nothing is computed then, by design).
"""

from __future__ import annotations

import collections
import dataclasses
import statistics
import threading
import time
from collections.abc import Callable

from stereonet_ros.core.predictor import StereoPredictor, native_bf16_cpu
from stereonet_ros.pipeline.resources import fastdds_profile

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
LOSS_WARN_FRACTION = 0.1
SIDES = ("left", "right")


@dataclasses.dataclass(frozen=True)
class HealthReport:
    level: int
    message: str
    values: dict[str, str]


class HealthMonitor:
    """Events with their times; report() judges the last ``window_s`` seconds. Thread-safe: the
    node's executor thread and its worker both record."""

    def __init__(self, *, window_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.window_s, self.clock = window_s, clock
        self.lock = threading.Lock()
        self.events: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self.latencies: collections.deque = collections.deque()  # (time, seconds)
        self.failures: collections.Counter = collections.Counter()
        self.last_failure = ""
        self.conditions: dict[str, str] = {}
        self.faults: dict[str, str] = {}

    def record(self, event: str) -> None:
        """One of: pair (a complete pair reached the worker's mailbox), dropped (a waiting pair was
        replaced by a newer one), unwatched (nobody subscribes: not computed), published."""
        with self.lock:
            self.events[event].append(self.clock())

    def received(self, side: str, *, missing_before: int = 0) -> None:
        """One image of ``side`` arrived; ``missing_before``: frames its stamps show were lost just before it."""
        with self.lock:
            now = self.clock()
            self.events[f"received:{side}"].append(now)
            self.events[f"gap:{side}"].extend([now] * missing_before)

    def unpaired(self, side: str, count: int) -> None:
        """``count`` images of ``side`` were dropped without a partner: the other side lost theirs."""
        with self.lock:
            self.events[f"unpaired:{side}"].extend([self.clock()] * count)

    def published(self, latency_s: float) -> None:
        with self.lock:
            now = self.clock()
            self.events["published"].append(now)
            self.latencies.append((now, latency_s))

    def warn(self, condition: str, message: str) -> None:
        """A standing condition (e.g. input that does not look rectified): WARN with this message
        for as long as nothing worse is wrong, until clear(condition)."""
        with self.lock:
            self.conditions[condition] = message

    def error(self, condition: str, message: str) -> None:
        """A standing fault the user must act on (e.g. adapt asked for with an unwritable
        adapt_output): ERROR with this message until clear(condition)."""
        with self.lock:
            self.faults[condition] = message

    def clear(self, condition: str) -> None:
        with self.lock:
            self.conditions.pop(condition, None)
            self.faults.pop(condition, None)

    def failed(self, kind: str, message: str) -> None:
        with self.lock:
            self.events["failed"].append(self.clock())
            self.failures[kind] += 1
            self.last_failure = f"{kind}: {message}"

    def report(self, context: dict[str, str] | None = None, *, input_qos: dict[str, str] | None = None) -> HealthReport:
        """The level, a message and key-values (rates per second, latency in ms, totals by kind);
        ``input_qos``: side -> the image subscription's QoS, named in a loss warning."""
        with self.lock:
            now = self.clock()
            recent = {event: self._count_recent(times, now) for event, times in self.events.items()}
            while self.latencies and self.latencies[0][0] < now - self.window_s:
                self.latencies.popleft()
            latencies = [seconds * 1e3 for _, seconds in self.latencies]
            failures, last_failure = dict(self.failures), self.last_failure
        pairs, published = recent.get("pair", 0), recent.get("published", 0)
        failed, dropped = recent.get("failed", 0), recent.get("dropped", 0)
        values = {"input pairs/s": f"{pairs / self.window_s:.2f}", "published/s": f"{published / self.window_s:.2f}",
                  "latency median ms": f"{statistics.median(latencies):.0f}" if latencies else "-",
                  "latency max ms": f"{max(latencies):.0f}" if latencies else "-",
                  "dropped (model slower than input)": str(dropped), "failed pairs": str(failed),
                  **{f"errors: {kind}": str(count) for kind, count in sorted(failures.items())}, **(context or {})}
        lost = {side: max(recent.get(f"gap:{side}", 0), recent.get(f"unpaired:{other}", 0))
                for side, other in zip(SIDES, reversed(SIDES))}
        arrived = {side: recent.get(f"received:{side}", 0) for side in SIDES}
        values.update({f"{side} images lost": str(lost[side]) for side in SIDES})
        return self._level(values, recent, lost, arrived, last_failure, input_qos or {})

    def _level(self, values: dict[str, str], recent: dict[str, int], lost: dict[str, int], arrived: dict[str, int],
               last_failure: str, input_qos: dict[str, str]) -> HealthReport:
        """The report's level and message from the window's counts: faults, then every warning at once."""
        pairs, published = recent.get("pair", 0), recent.get("published", 0)
        failed, dropped, unwatched = recent.get("failed", 0), recent.get("dropped", 0), recent.get("unwatched", 0)
        window = f"the last {self.window_s:g} s"
        with self.lock:
            faults = list(self.faults.values())
        if pairs and failed >= pairs and not published:
            faults.insert(0, f"every input pair in {window} failed; last: {last_failure}")
        if faults:
            return HealthReport(ERROR, "; ".join(faults), values)
        # Every cause at once: one warning must not hide another (lost images went unreported while
        # the node also warned that nothing was published).
        warnings = []
        if pairs and not published and unwatched < pairs:
            warnings.append(f"input pairs arrive ({pairs / self.window_s:.1f}/s) but nothing was published "
                            f"in {window}: is the model still compiling, or stuck?")
        with self.lock:
            warnings.extend(self.conditions.values())
        losing = [side for side in SIDES if lost[side] > LOSS_WARN_FRACTION * (lost[side] + arrived[side])]
        if losing:
            warnings.append(_loss_message(losing, lost, arrived, window, input_qos))
        if pairs and dropped > pairs / 2:
            warnings.append(f"{dropped} of {pairs} pairs in {window} dropped: the model is slower than the camera; "
                            "lower its rate or use a lighter variant (k: 4, fewer refinement levels)")
        if warnings:
            return HealthReport(WARN, "; ".join(warnings), values)
        if not pairs:
            return HealthReport(OK, f"no input pairs in {window}", values)
        if unwatched >= pairs:
            return HealthReport(OK, "input pairs arrive, nobody subscribes: nothing is computed", values)
        return HealthReport(OK, f"{published / self.window_s:.1f} frames/s published, latency median "
                                f"{values['latency median ms']} ms", values)

    def _count_recent(self, times: collections.deque, now: float) -> int:
        while times and times[0] < now - self.window_s:
            times.popleft()
        return len(times)


def _loss_message(losing: list[str], lost: dict[str, int], arrived: dict[str, int], window: str,
                  input_qos: dict[str, str]) -> str:
    try:
        profile = str(fastdds_profile())
    except FileNotFoundError:
        profile = "fastdds_large_shm.xml (shipped with stereonet_ros)"
    sides = "; ".join(f"{side}: {lost[side]} of {lost[side] + arrived[side]} (input QoS "
                      f"{input_qos.get(side, 'unknown')})" for side in losing)
    return (f"images are being lost before they reach this node in {window}, {sides}. Large images sent back to "
            "back are lost in transport when delivered best effort: have the camera driver publish reliable (with "
            "qos_reliability auto this node then subscribes reliable), or start the driver with the shipped Fast DDS "
            f"profile, FASTRTPS_DEFAULT_PROFILES_FILE={profile}")


FIRST_FRAMES = 5  # the median of the first frames' inference: one compilation does not skew it
SLOW_CPU_ADVICE = ("what helps on this CPU: input_scale 0.25 with matcher_scale 0.5 (with guide: sgbm it still "
                   "beats SGBM in EPE and bad-2 on both sets measured, the cheapest setting that does: about 8x "
                   "faster than full size on a 2-core AVX2 CPU), input_scale 0.5 (also beats SGBM on both, about "
                   "4x faster), or a CUDA GPU (device: auto uses it); docs/speed.md has the figures")
BF16_UNUSED_ADVICE = "this CPU computes bf16 natively: precision auto (bf16) runs several times faster than fp32"


class SpeedNote:
    """What the node says about its precision and speed, as information (level OK, never a
    standing WARN): why it runs in its precision, the median inference time of its first
    FIRST_FRAMES frames, and what would make it faster where the CPU is the reason it is slow.

    precision: the predictor's; reason: its precision_reason; on_cpu: the device is a CPU;
    native_bf16: the CPU computes bf16 natively."""

    def __init__(self, *, precision: str, reason: str, on_cpu: bool, native_bf16: bool) -> None:
        self.reason = reason
        self.advice = ""
        if on_cpu and precision == "fp32":
            self.advice = BF16_UNUSED_ADVICE if native_bf16 else SLOW_CPU_ADVICE
        self._first: list[float] = []
        self.first_frames_ms: float | None = None

    @classmethod
    def of(cls, predictor: StereoPredictor) -> SpeedNote:
        return cls(precision=predictor.precision, reason=predictor.precision_reason,
                   on_cpu=predictor.device.type == "cpu", native_bf16=native_bf16_cpu())

    def start_message(self) -> str:
        return f"precision {self.reason}" + (f"; {self.advice}" if self.advice else "")

    def record(self, inference_s: float) -> str | None:
        """One frame's inference time (s). Returns the log line once, when the first frames are in."""
        if self.first_frames_ms is not None:
            return None
        self._first.append(inference_s)
        if len(self._first) < FIRST_FRAMES:
            return None
        self.first_frames_ms = statistics.median(self._first) * 1e3
        return (f"first {FIRST_FRAMES} frames: inference median {self.first_frames_ms:.0f} ms "
                f"({1e3 / self.first_frames_ms:.2f} frames/s at most) in {self.reason}"
                + (f"; {self.advice}" if self.advice else ""))

    def values(self) -> dict[str, str]:
        """Key-values for /diagnostics and ~/status."""
        first = f"{self.first_frames_ms:.0f}" if self.first_frames_ms is not None else "-"
        return {"precision why": self.reason, f"first {FIRST_FRAMES} frames inference median ms": first,
                **({"what helps": self.advice} if self.advice else {})}
