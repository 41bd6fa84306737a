"""Pairing of left/right images (and their CameraInfo) by stamp, in one place.

ROS-free: messages are opaque, stamps are integer nanoseconds. The node feeds it from its
subscription callbacks, the replay from a bag's time-ordered messages.

* Images pair exactly (equal stamps) or approximately (nearest stamp within ``slop``).
* Queues are bounded: each side keeps at most ``queue_size`` unpaired images; an image older than a
  completed pair can never pair any more and is dropped and counted.
* CameraInfo is latched: a pair takes the info with its own stamp if it arrived, else the latest
  one received on that side (calibration is static, and drivers often publish it less often).
  Topics are not ordered against each other, so while a side's infos have been arriving in step
  with its images (stamps equal), a pair waits for the info with its own stamp; if the next pair
  completes first, that side is taken to publish infos less often and the latched one is used.
  A pair that completes before any CameraInfo waits too. Only the newest pair ever waits.
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

SIDES = ("left", "right")


@dataclasses.dataclass
class StereoFrame:
    """A complete input set. stamp_ns: the left image's stamp (outputs carry it)."""

    stamp_ns: int
    left_image: Any
    right_image: Any
    left_info: Any
    right_info: Any


class StereoSynchronizer:
    """slop_ns = 0: exact stamps; > 0: approximate, nearest partner within slop_ns nanoseconds."""

    def __init__(self, *, slop_ns: int = 0, queue_size: int = 5, info_cache: int = 10,
                 require_info: bool = True) -> None:
        """require_info False: pairs complete without CameraInfo (frames carry None infos), for
        recordings that have none; the pipeline then publishes disparity without scale."""
        if slop_ns < 0:
            raise ValueError(f"slop must be >= 0, got {slop_ns} ns")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.slop_ns = slop_ns
        self.queue_size = queue_size
        self._images = {side: collections.deque() for side in SIDES}
        self._infos = {side: collections.OrderedDict() for side in SIDES}
        self._info_cache = info_cache
        self.require_info = require_info
        self._latest_info: dict[str, Any] = dict.fromkeys(SIDES)
        self._in_step = dict.fromkeys(SIDES, False)
        self._waiting: tuple[int, Any, Any] | None = None
        self.unmatched = dict.fromkeys(SIDES, 0)  # images dropped without a partner, per side

    def add_image(self, side: str, stamp_ns: int, msg: Any) -> StereoFrame | None:
        """Offer one image; returns the completed frame, if this image completes one."""
        other = "right" if self._check(side) == "left" else "left"
        partner_index = self._find_partner(self._images[other], stamp_ns)
        if partner_index is None:
            queue = self._images[side]
            queue.append((stamp_ns, msg))
            while len(queue) > self.queue_size:
                queue.popleft()
                self.unmatched[side] += 1
            return None
        partner_stamp, partner = self._images[other][partner_index]
        # Everything up to the partner on the other side, and older on this side, can never pair now.
        for _ in range(partner_index + 1):
            self._images[other].popleft()
        self.unmatched[other] += partner_index
        self._drop_older(side, stamp_ns)
        left_stamp, left, right = (stamp_ns, msg, partner) if side == "left" else (partner_stamp, partner, msg)
        if self._waiting is not None:
            # A newer pair overtook the one waiting for its exact-stamp info: that info stream is not
            # in step with the images, so latch from now on.
            waiting_stamp = self._waiting[0]
            for info_side in SIDES:
                if waiting_stamp not in self._infos[info_side]:
                    self._in_step[info_side] = False
            self._waiting = None
        return self._with_infos(left_stamp, left, right)

    def add_info(self, side: str, stamp_ns: int, msg: Any) -> StereoFrame | None:
        """Offer one CameraInfo; returns a frame that was waiting for it, if it completes one."""
        cache = self._infos[self._check(side)]
        cache[stamp_ns] = msg
        while len(cache) > self._info_cache:
            cache.popitem(last=False)
        self._latest_info[side] = msg
        if self._waiting is not None:
            stamp, left, right = self._waiting
            self._waiting = None
            return self._with_infos(stamp, left, right)
        return None

    def flush_waiting(self) -> StereoFrame | None:
        """Give up waiting for the exact-stamp info: complete the waiting pair with the latched
        infos (the node calls this on a short timer, the replay at the end of the bag). Sides that
        made it wait are taken to publish infos less often from now on."""
        if self._waiting is None or self.missing_info_sides():
            return None
        stamp, left, right = self._waiting
        self._waiting = None
        for side in SIDES:
            if stamp not in self._infos[side]:
                self._in_step[side] = False
        return self._with_infos(stamp, left, right)

    @property
    def unmatched_images(self) -> int:
        """Images of either side dropped without a partner."""
        return sum(self.unmatched.values())

    @property
    def waiting_for_info(self) -> bool:
        """True while a complete image pair waits for its first CameraInfo."""
        return self._waiting is not None

    def missing_info_sides(self) -> list[str]:
        return [side for side in SIDES if self._latest_info[side] is None]

    def _with_infos(self, stamp_ns: int, left: Any, right: Any) -> StereoFrame | None:
        if not self.require_info:
            return StereoFrame(stamp_ns=stamp_ns, left_image=left, right_image=right, left_info=None, right_info=None)
        infos = []
        for side in SIDES:
            exact = self._infos[side].get(stamp_ns)
            if exact is not None:
                self._in_step[side] = True
                infos.append(exact)
            elif self._in_step[side]:
                infos.append(None)  # its own info is probably on the way
            else:
                infos.append(self._latest_info[side])
        if infos[0] is None or infos[1] is None:
            self._waiting = (stamp_ns, left, right)
            return None
        return StereoFrame(stamp_ns=stamp_ns, left_image=left, right_image=right, left_info=infos[0],
                           right_info=infos[1])

    def _find_partner(self, queue: collections.deque, stamp_ns: int) -> int | None:
        best, best_gap = None, None
        for index, (stamp, _) in enumerate(queue):
            gap = abs(stamp - stamp_ns)
            if gap <= self.slop_ns and (best_gap is None or gap < best_gap):
                best, best_gap = index, gap
        return best

    def _drop_older(self, side: str, stamp_ns: int) -> None:
        queue = self._images[side]
        kept = [(stamp, msg) for stamp, msg in queue if stamp > stamp_ns]
        self.unmatched[side] += len(queue) - len(kept)
        queue.clear()
        queue.extend(kept)

    @staticmethod
    def _check(side: str) -> str:
        if side not in SIDES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        return side


class SequenceGaps:
    """Samples lost between one publisher and this subscriber, told from the publication sequence
    number DDS gives every sample a writer sends (rmw's message info): consecutive per publisher,
    so a jump of n means n - 1 samples never arrived. Exact where the stamps cannot tell (a few
    frames received out of many); meaningful for one publisher only (the caller checks). A number
    that does not increase (a restarted publisher counts from 1 again) starts again."""

    def __init__(self) -> None:
        self.last: int | None = None
        self.missing = 0

    def observe(self, sequence: int) -> int:
        """Record one sample's sequence number; returns how many samples are missing before it."""
        previous, self.last = self.last, sequence
        if previous is None or sequence <= previous:
            return 0
        missing = sequence - previous - 1
        self.missing += missing
        return missing


class StampGaps:
    """Frames missing from one camera stream, told from its stamps: a camera publishes at a fixed
    rate, so its steps between stamps are whole multiples of the period, and a step of n periods
    means n - 1 frames never arrived. The period is the shortest of the last ``window`` steps
    (losses only lengthen steps); nothing is counted until ``min_steps`` steps have been seen, nor
    while the steps are not whole multiples of it (a stream without a fixed rate), nor across a
    step of more than ``restart_periods`` periods: transport loses a few frames at a time, and a
    longer silence is a pause (a driver restarting, a camera stalled, a bag looping), after which
    the history starts again. When the period first becomes known, the steps seen before it are
    counted too."""

    def __init__(self, *, window: int = 21, min_steps: int = 5, restart_periods: int = 5) -> None:
        self.steps: collections.deque = collections.deque(maxlen=window)
        self.min_steps, self.restart_periods = min_steps, restart_periods
        self.last_stamp: int | None = None
        self.missing = 0
        self._counted = False  # whether the steps in the history have been counted

    def observe(self, stamp_ns: int) -> int:
        """Record one stamp (ns); returns how many frames are missing before it (usually 0)."""
        if self.last_stamp is not None and stamp_ns <= self.last_stamp:
            return 0  # a repeat or out of order: nothing to learn
        previous, self.last_stamp = self.last_stamp, stamp_ns
        if previous is None:
            return 0
        step, period = stamp_ns - previous, self.steady_period()
        if period is not None and step > self.restart_periods * period:
            self.steps.clear()
            self._counted = False
            return 0
        self.steps.append(step)
        period = self.steady_period()
        if period is None:
            return 0
        counted = list(self.steps) if not self._counted else [step]
        self._counted = True
        missing = sum(self._missing_in(value, period) for value in counted)
        self.missing += missing
        return missing

    def _missing_in(self, step: int, period: int) -> int:
        periods = round(step / period)
        return periods - 1 if 1 < periods <= self.restart_periods else 0

    def steady_period(self) -> int | None:
        """The stream's period in ns when its recent steps are whole multiples (within 20 %) of the
        shortest one, 80 % of them at least; else None."""
        if len(self.steps) < self.min_steps:
            return None
        period = min(self.steps)
        whole = sum(abs(step / period - round(step / period)) <= 0.2 for step in self.steps)
        return period if whole >= 0.8 * len(self.steps) else None
