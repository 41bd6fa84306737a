"""The online adaptation's frame reservoir: the camera's frames as the network sees them (rectified,
at input_scale, RGB uint8), at most ``capacity`` of them. ROS-free; the supervisor (worker.py) owns
one and sends what it keeps to the worker process.

A view too alike a kept one (thumbnails closer than MIN_VIEW_DIFFERENCE) is skipped, so a robot
standing still keeps one view, and no view is both trained on and held back. Once full, a new view
replaces a random slot with probability capacity / views seen (reservoir sampling: the kept views
stay spread over the whole run). Every ``hold_out_every``-th slot is held back, as stereonet_adapt
holds back frames.
"""

from __future__ import annotations

import collections
import dataclasses

import cv2
import numpy as np

from stereonet_ros.adaptation.loop import MIN_FRAMES, rgb_view
from stereonet_ros.core.predictor import scaled_views

# Normalised 32x24 grey thumbnails, mean absolute difference: below distinct frames, above sensor
# noise, small shifts and exposure changes (the figures: docs/adaptation.md, "Where the defaults come from").
THUMBNAIL_SIZE = (32, 24)
MIN_VIEW_DIFFERENCE = 0.15


def view_thumbnail(image: np.ndarray) -> np.ndarray:
    """(24, 32) float32: the view in grey, area-averaged, zero mean and unit spread (so exposure
    changes alone do not make a new view)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    small = cv2.resize(grey.astype(np.float32), THUMBNAIL_SIZE, interpolation=cv2.INTER_AREA)
    return (small - small.mean()) / (small.std() + 1e-6)


def as_uint8(image: np.ndarray) -> np.ndarray:
    """uint8 views for the teacher (SGBM) and the reservoir: uint16 keeps its high byte, float 0..1 is scaled."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    return (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


@dataclasses.dataclass
class KeptFrame:
    """A reservoir slot's frame: left, right (H, W, 3) RGB uint8 at the network's resolution."""

    slot: int
    held: bool
    left: np.ndarray
    right: np.ndarray
    thumbnail: np.ndarray


class FrameReservoir:
    """At most ``capacity`` views of the camera, spread over time and over views (module docstring)."""

    def __init__(self, capacity: int, *, hold_out_every: int = 4, seed: int = 0) -> None:
        if capacity < MIN_FRAMES:
            raise ValueError(f"the reservoir needs room for at least {MIN_FRAMES} frames, got {capacity}")
        self.capacity, self.hold_out_every = capacity, hold_out_every
        self.frames: dict[int, KeptFrame] = {}
        # thumbnails of views that left training slots: such a view may not come back held back
        self.evicted_training: collections.deque = collections.deque(maxlen=4 * capacity)
        self.offered = self.too_alike = self.views_seen = 0
        self.rng = np.random.default_rng(seed)

    def is_held(self, slot: int) -> bool:
        return slot % self.hold_out_every == self.hold_out_every // 2

    @property
    def held_count(self) -> int:
        return sum(frame.held for frame in self.frames.values())

    def offer(self, left: np.ndarray, right: np.ndarray, *, color_order: str = "rgb",
              input_scale: float = 1.0) -> KeptFrame | None:
        """Consider one decoded pair ((H, W) or (H, W, 3), uint8/uint16/float); returns the kept
        frame (and the slot it took) or None when it was skipped."""
        self.offered += 1
        thumbnail = view_thumbnail(as_uint8(left))
        if any(float(np.abs(thumbnail - kept.thumbnail).mean()) < MIN_VIEW_DIFFERENCE for kept in self.frames.values()):
            self.too_alike += 1
            return None
        self.views_seen += 1
        if len(self.frames) < self.capacity:
            slot = len(self.frames)
        else:
            slot = int(self.rng.integers(self.views_seen))
            if slot >= self.capacity:
                return None
        if self.is_held(slot) and any(float(np.abs(thumbnail - old).mean()) < MIN_VIEW_DIFFERENCE
                                      for old in self.evicted_training):
            self.too_alike += 1  # trained on before: it would flatter the held-back figure
            return None
        replaced = self.frames.get(slot)
        if replaced is not None and not replaced.held:
            self.evicted_training.append(replaced.thumbnail)
        # copies: the decoded views may be a message's buffer
        left, right = (np.array(rgb_view(as_uint8(view), color_order), order="C", copy=True)
                       for view in scaled_views([left, right], input_scale))
        kept = KeptFrame(slot=slot, held=self.is_held(slot), left=left, right=right, thumbnail=thumbnail)
        self.frames[slot] = kept
        return kept
