"""The guide (issue 43): the classical matcher's confident pixels beside the network, per frame.

Shared by the frame's work (pipeline/frame.py: the node, the replay, the fleet) and the evaluator,
so that what `stereonet_eval --guide sgbm` measures is what the node serves. ROS-free.

The matcher (core/matcher.py: guide_matcher, SGBM with the teacher's left-right check, the
leftmost columns matched too) runs on each frame at its full resolution, on a thread of its own:
beside the network when the network is unguided, before its refinements when it is hint-aware
(they take the hints). Then the result is fused (core/matcher.py: fuse_with_hints): the
matcher's pixels where it has them, the background in its occlusion-like holes, the network
elsewhere. A pixel a hint decides has the confidence HINT_CONFIDENCE, one the occlusion fill
decides OCCLUSION_CONFIDENCE, the rest the network's.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from stereonet_ros.core.matcher import (
    HINT_CONFIDENCE,
    OCCLUSION_CONFIDENCE,
    fuse_with_hints,
    guide_hints,
    guide_matcher,
    occlusion_fill,
)
from stereonet_ros.core.predictor import Prediction, StereoPredictor

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _matcher_pool() -> ThreadPoolExecutor:
    """The one thread the matcher runs on, beside the network (OpenCV releases the GIL), shared by
    every guide of the process (a model switch makes a new one, not a thread)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=1, thread_name_prefix="stereonet_matcher")
        return _POOL


class Guide:
    """The guide for one predictor. matcher_seconds: the last predict_batch's matcher time (s)."""

    def __init__(self, predictor: StereoPredictor) -> None:
        self.predictor = predictor
        self.settings = guide_matcher(predictor.config.max_disparity)  # the network's search range
        self.matcher_seconds = 0.0

    def hints(self, left: np.ndarray, right: np.ndarray, color_order: str = "rgb") -> tuple[np.ndarray, float]:
        """One frame's hints ((H, W) float32 px, NaN where the matcher is silent) and the seconds
        they took."""
        start = time.perf_counter()
        found = guide_hints(left, right, self.settings, color_order=color_order)
        return found, time.perf_counter() - start

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *, color_order: str = "rgb",
                      input_scale: float = 1.0) -> list[Prediction]:
        """The guided predictions of frames of one size (StereoPredictor.predict_batch's inputs)."""
        jobs = [_matcher_pool().submit(self.hints, left, right, color_order) for left, right in zip(lefts, rights)]
        if self.predictor.hint_aware:
            found = [job.result() for job in jobs]
            predictions = self.predictor.predict_batch(lefts, rights, color_order=color_order,
                                                       input_scale=input_scale, hints=[hints for hints, _ in found])
        else:
            predictions = self.predictor.predict_batch(lefts, rights, color_order=color_order, input_scale=input_scale)
            found = [job.result() for job in jobs]
        self.matcher_seconds = sum(seconds for _, seconds in found)
        return [self.combine(prediction, hints) for prediction, (hints, _) in zip(predictions, found)]

    def combine(self, prediction: Prediction, hints: np.ndarray) -> Prediction:
        """The network's prediction with the frame's hints in it (see the module docstring)."""
        hinted = np.isfinite(hints)
        background = occlusion_fill(hints)
        filled = np.where(np.isfinite(background), np.float32(OCCLUSION_CONFIDENCE), prediction.confidence)
        confidence = np.where(hinted, np.float32(HINT_CONFIDENCE), filled)
        return Prediction(disparity=fuse_with_hints(prediction.disparity, hints, background=background),
                          confidence=confidence.astype(np.float32))
