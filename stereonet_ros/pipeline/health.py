"""How the node is doing, in the terms of diagnostic_msgs: OK, WARN or ERROR with a message a
person can act on, judged over a sliding window of recent events. ROS-free: the node feeds the
events and turns the report into a DiagnosticArray.

Levels (window = the node's status_period):
* ERROR: pairs arrived and every one of them failed (bad images, inference errors...).
* WARN: pairs arrived but nothing was published; or more than half of them were dropped because
  the model is slower than the camera.
* OK: otherwise, including no input at all and no subscriber (nothing is computed then, by design).
"""

from __future__ import annotations

import collections
import dataclasses
import statistics
import threading
import time
from collections.abc import Callable

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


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

    def record(self, event: str) -> None:
        """One of: pair (a complete pair reached the worker's mailbox), dropped (a waiting pair was
        replaced by a newer one), unwatched (nobody subscribes: not computed), published."""
        with self.lock:
            self.events[event].append(self.clock())

    def published(self, latency_s: float) -> None:
        with self.lock:
            now = self.clock()
            self.events["published"].append(now)
            self.latencies.append((now, latency_s))

    def failed(self, kind: str, message: str) -> None:
        with self.lock:
            self.events["failed"].append(self.clock())
            self.failures[kind] += 1
            self.last_failure = f"{kind}: {message}"

    def report(self, context: dict[str, str] | None = None) -> HealthReport:
        """The level, a message and key-values (rates per second, latency in ms, totals by kind)."""
        with self.lock:
            now = self.clock()
            recent = {event: self._count_recent(times, now) for event, times in self.events.items()}
            while self.latencies and self.latencies[0][0] < now - self.window_s:
                self.latencies.popleft()
            latencies = [seconds * 1e3 for _, seconds in self.latencies]
            failures, last_failure = dict(self.failures), self.last_failure
        pairs, published = recent.get("pair", 0), recent.get("published", 0)
        failed, dropped, unwatched = recent.get("failed", 0), recent.get("dropped", 0), recent.get("unwatched", 0)
        values = {"input pairs/s": f"{pairs / self.window_s:.2f}", "published/s": f"{published / self.window_s:.2f}",
                  "latency median ms": f"{statistics.median(latencies):.0f}" if latencies else "-",
                  "latency max ms": f"{max(latencies):.0f}" if latencies else "-",
                  "dropped (model slower than input)": str(dropped), "failed pairs": str(failed),
                  **{f"errors: {kind}": str(count) for kind, count in sorted(failures.items())}, **(context or {})}
        window = f"the last {self.window_s:g} s"
        if pairs and failed >= pairs and not published:
            return HealthReport(ERROR, f"every input pair in {window} failed; last: {last_failure}", values)
        if pairs and not published and unwatched < pairs:
            return HealthReport(WARN, f"input pairs arrive ({pairs / self.window_s:.1f}/s) but nothing was published "
                                      f"in {window}: is the model still compiling, or stuck?", values)
        if pairs and dropped > pairs / 2:
            return HealthReport(WARN, f"{dropped} of {pairs} pairs in {window} dropped: the model is slower than the "
                                      "camera; lower its rate or use a lighter variant (k: 4, fewer refinement levels)",
                                values)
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
