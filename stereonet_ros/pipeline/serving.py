"""The ROS-free machinery a serving node runs on: the newest-wins mailbox between the thread that
pairs and the one that infers, the counters and timings its status reports, and the CPU threads
inference runs on. The node (ros/node.py) wires them to its topics and timers."""

from __future__ import annotations

import math
import statistics
import threading
import time
from collections import deque
from typing import Any

import cv2
import torch


class Mailbox:
    """One slot between the executor thread (put) and the inference thread (take): a new pair
    replaces the one waiting, so a camera faster than the model costs dropped frames, never a
    growing queue or growing latency."""

    def __init__(self) -> None:
        self._ready = threading.Condition()
        self._item = None
        self._open = True

    def put(self, item) -> bool:
        """Leave ``item`` for the taker; True when it replaced one not taken yet."""
        return self.replace(item) is not None

    def replace(self, item):
        """Leave ``item`` for the taker; the one it replaced (not taken yet), else None."""
        with self._ready:
            replaced, self._item = self._item, item
            self._ready.notify()
        return replaced

    def take(self):
        """The item left, once there is one; None once closed."""
        with self._ready:
            while self._item is None and self._open:
                self._ready.wait(timeout=0.5)
            if not self._open:
                return None
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake the taker: take() returns None from now on."""
        with self._ready:
            self._open = False
            self._ready.notify_all()


# What each timer measures (node status keys are <name>_ms_median):
TIMINGS = {
    "decode": "image conversion and the size, encoding and CameraInfo checks",
    "inference": "the network alone (normalisation, padding, forward pass, copy back); with the guide, "
                 "waiting for the matcher too",
    "matcher": "the guide's classical matcher (SGBM + left-right check), frames that ran it only: beside the "
               "network (an unguided checkpoint) or before its refinements (a hint-aware one)",
    "frame": "the worker's whole frame: decode, inference, outputs and publishing",
    "pipeline": "pair complete -> published, waiting in the mailbox included",
    "latency": "camera stamp -> published (meaningful when camera and node clocks agree)",
}


class InferenceThreads:
    """inference_threads: when set, the threads inference runs on; 0: every core, less those the
    online adaptation's worker holds while it runs (every core again once it ends or stops)."""

    def __init__(self, params: dict[str, Any], *, logger) -> None:
        self._params, self._logger = params, logger
        self.cores = torch.get_num_threads()  # torch's default before any change: one per core
        if params["inference_threads"]:
            torch.set_num_threads(params["inference_threads"])
        self.in_use = params["inference_threads"] or self.cores  # what the last frame ran on

    def wanted(self, held_by_adaptation: int) -> int:
        return self._params["inference_threads"] or max(1, self.cores - held_by_adaptation)

    def use(self, *, held_by_adaptation: int) -> None:
        """On the inference thread, between frames: torch's thread count is the calling thread's.
        OpenCV (the guide's matcher) gets the same cores: it runs beside the network on them, and
        at 960x540 one thread fewer for it measured no faster at full size and slower at
        input_scale 0.5 (docs/speed.md); the adaptation worker's core stays out of both."""
        wanted = self.in_use = self.wanted(held_by_adaptation)
        if cv2.getNumThreads() != wanted:
            cv2.setNumThreads(wanted)
        if torch.get_num_threads() != wanted:
            torch.set_num_threads(wanted)
            left = self.cores - wanted if not self._params["inference_threads"] else 0
            self._logger.info(f"inference on {wanted} of {self.cores} CPU thread(s)"
                              + (f" ({left} left to the adaptation worker)" if left > 0 else ""))


class Stats:
    """Counters and recent timings, shared by the worker (writes) and the status timer (reads)."""

    def __init__(self, window: int = 100) -> None:
        self.lock = threading.Lock()
        self.frames = 0
        self.dropped_stale = 0
        self.matcher_failures = 0  # frames the guide's matcher failed on (served by the network alone)
        self.skipped_no_subscriber = 0
        self.size_changes = 0
        self.input_size = ""
        self.depth_missing = ""  # why the last frame had no depth (unusable CameraInfo), or empty
        self.input_warning = ""  # the input does not look rectified (said once), or empty
        self.errors: dict[str, int] = {}
        self.last_errors: dict[str, str] = {}  # kind -> the latest message, for the status
        self._logged_at: dict[str, float] = {}  # kind -> when it was last logged (throttle)
        self.received = {"left": 0, "right": 0}
        self.timings = {name: deque(maxlen=window) for name in TIMINGS}
        self.done_at: deque = deque(maxlen=window)

    def count_error(self, kind: str, message: str, *, throttle_s: float) -> bool:
        """Count an error of ``kind`` (any thread); True when it is to be logged: the first of its
        kind in ``throttle_s`` seconds."""
        now = time.monotonic()
        with self.lock:
            self.errors[kind] = self.errors.get(kind, 0) + 1
            self.last_errors[kind] = message
            if now - self._logged_at.get(kind, -math.inf) < throttle_s:
                return False
            self._logged_at[kind] = now
            return True

    def record(self, **seconds: float) -> None:
        """One published frame's timings, in seconds, named as in TIMINGS."""
        with self.lock:
            self.frames += 1
            for name, value in seconds.items():
                self.timings[name].append(value)
            self.done_at.append(time.monotonic())

    def forget(self, name: str) -> None:
        """Drop the recent timings of ``name`` (TIMINGS): what they measured no longer runs."""
        with self.lock:
            self.timings[name].clear()

    def summary(self) -> dict[str, Any]:
        with self.lock:
            span = self.done_at[-1] - self.done_at[0] if len(self.done_at) > 1 else 0.0
            return {
                "frames": self.frames,
                "fps": (len(self.done_at) - 1) / span if span > 0 else 0.0,
                **{f"{name}_ms_median": statistics.median(values) * 1e3 if values else 0.0
                   for name, values in self.timings.items()},
                "dropped_stale": self.dropped_stale,
                "input_size": self.input_size,
                "size_changes": self.size_changes,
                "depth_missing": self.depth_missing,
                "input_warning": self.input_warning,
                "skipped_no_subscriber": self.skipped_no_subscriber,
                "received": dict(self.received),
                "errors": dict(self.errors),
                "last_errors": dict(self.last_errors),
            }
