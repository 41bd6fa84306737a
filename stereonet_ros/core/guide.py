"""The guide (issue 43): the classical matcher's confident pixels beside the network, per frame.

Shared by the frame's work (pipeline/frame.py: the node, the replay, the fleet) and the evaluator,
so that what `stereonet_eval --guide sgbm` measures is what the node serves. ROS-free.

The matcher (core/matcher.py: guide_matcher, SGBM with the teacher's left-right check, the
leftmost columns matched too) runs on each frame on a thread of its own: beside the network when
the network is unguided, before its refinements when it is hint-aware (they take the hints). Its
search range covers what the network covers at the frame's input_scale (max_disparity /
input_scale), so a near object the network can see is not given a false hint (issue 49). Then
the result is fused on the network's device (core/fusion.py): the matcher's pixels where it has
them, the background in its occlusion-like holes, left of each row's first hint the band line
(the line of that row's first hints, where the rows around agree on it), elsewhere the row's
nearest hint on the side the network's value is nearer to (or that value, where neither is within
SNAP_PX). A pixel a hint decides has the confidence HINT_CONFIDENCE, one the occlusion fill decides
OCCLUSION_CONFIDENCE, one the band line decides BAND_LINE_CONFIDENCE, the rest the network's. A
matcher that fails (a cv2.error, anything) leaves that frame to the network.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import cv2
import numpy as np
import torch

from stereonet_ros.core import fusion
from stereonet_ros.core.matcher import MatcherSettings, guide_hints, guide_matcher
from stereonet_ros.core.predictor import Prediction, StereoPredictor, scaled_views

LOGGER = logging.getLogger("stereonet_ros.core.guide")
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


def matcher_settings(max_disparity: int, *, input_scale: float = 1.0, matcher_scale: float = 1.0) -> MatcherSettings:
    """The guide's matcher for a network searching ``max_disparity`` px at ``input_scale``, run
    on the images scaled by ``matcher_scale``: its range covers the network's, max_disparity /
    input_scale px of the full image, in the matcher's own pixels."""
    return guide_matcher(math.ceil(max_disparity / min(input_scale, 1.0) * matcher_scale))


def served_hints(left: np.ndarray, right: np.ndarray, *, max_disparity: int, input_scale: float = 1.0,
                 color_order: str = "rgb") -> np.ndarray:
    """The hints the node serves a frame with (the trainer makes its own with this too, so a
    network learns on the holes it will be served): the guide's matcher at the frame's full
    resolution over what a network searching ``max_disparity`` px at ``input_scale`` covers.
    left, right: (H, W) or (H, W, 3) images -> (H, W) float32 px, NaN where the matcher is silent."""
    return guide_hints(left, right, matcher_settings(max_disparity, input_scale=input_scale), color_order=color_order)


@dataclasses.dataclass
class StageSeconds:
    """One guided batch's time, by stage (s). matcher: the matcher's own time, summed over the
    batch's pairs (on its own thread, beside the network); network: the predictor's call; wait:
    how long the frame waited for the matcher after the network (the matcher's share that did
    not hide behind it; the matcher's time includes its hints' part of the fusion, fusion.prepare,
    done on its thread); fusion: the rest of the fusion on the network's device, after the
    network, with the copy back."""

    matcher: float = 0.0
    network: float = 0.0
    wait: float = 0.0
    fusion: float = 0.0


class Guide:
    """The guide for one predictor. matcher_scale: the matcher runs on the images resized by this
    factor (1: full resolution; below 1, its hints are brought back to the full size, nearest
    neighbour); 0: the frame's input_scale, the network's own; stages: the last
    predict_batch's StageSeconds; matcher_failures: frames the matcher failed on since this guide
    was made (each one served by the network alone)."""

    def __init__(self, predictor: StereoPredictor, *, matcher_scale: float = 0.0) -> None:
        self.predictor = predictor
        self.matcher_scale = matcher_scale
        self.stages = StageSeconds()
        self.matcher_failures = 0
        self.last_failure = ""

    @property
    def matcher_scale(self) -> float:
        return self._matcher_scale

    @matcher_scale.setter
    def matcher_scale(self, value: float) -> None:
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"matcher_scale must be 0 (the network's input_scale) or in (0, 1], got {value}")
        self._matcher_scale = value

    @property
    def matcher_seconds(self) -> float:
        """The last predict_batch's matcher time (s), overlapped or not."""
        return self.stages.matcher

    def hints(self, left: np.ndarray, right: np.ndarray, color_order: str = "rgb", *,
              input_scale: float = 1.0) -> tuple[np.ndarray, float]:
        """One frame's hints ((H, W) float32 px of the full image, NaN where the matcher is silent)
        and the seconds they took; raises what the matcher raises."""
        start = time.perf_counter()
        max_disparity = self.predictor.config.max_disparity
        scale = self.matcher_scale or min(input_scale, 1.0)
        if scale < 1.0:
            height, width = left.shape[:2]
            small_left, small_right = scaled_views([left, right], scale)
            settings = matcher_settings(max_disparity, input_scale=input_scale, matcher_scale=scale)
            found = guide_hints(small_left, small_right, settings, color_order=color_order)
            ratio = np.float32(width / found.shape[1])
            found = cv2.resize(found, (width, height), interpolation=cv2.INTER_NEAREST) * ratio
        else:
            found = served_hints(left, right, max_disparity=max_disparity, input_scale=input_scale,
                                 color_order=color_order)
        return found, time.perf_counter() - start

    def _job(self, left: np.ndarray, right: np.ndarray, color_order: str,
             input_scale: float) -> tuple[np.ndarray, float, fusion.Prepared]:
        """One matcher job: the frame's hints and, while the network still runs, their part of
        the fusion on the network's device (fusion.prepare), so that only the rest follows the
        network (issue 49). The seconds count both: the matcher's thread is busy that long."""
        found, seconds = self.hints(left, right, color_order, input_scale=input_scale)
        start = time.perf_counter()
        with torch.inference_mode():
            prepared = fusion.prepare(torch.from_numpy(found)[None].to(self.predictor.device))
        return found, seconds + time.perf_counter() - start, prepared

    def _collect(self, jobs: Sequence[Future],
                 shapes: Sequence[tuple[int, int]]) -> tuple[list[np.ndarray], list[fusion.Prepared | None]]:
        """The jobs' hints and their prepared fusion; a failed job's hints are all NaN (the
        network serves that frame) and it has none prepared, counted."""
        found, prepared, self.stages.matcher = [], [], 0.0
        for job, shape in zip(jobs, shapes):
            try:
                hints, seconds, ready = job.result()
            except Exception as error:  # any matcher failure costs the frame its hints, not its output
                self.matcher_failures += 1
                lines = str(error).strip().splitlines()  # cv2.error's last line holds the reason
                self.last_failure = f"{type(error).__name__}: {lines[-1] if lines else ''}"
                LOGGER.debug("matcher failed: %s", self.last_failure)
                hints, seconds, ready = np.full(shape, np.nan, dtype=np.float32), 0.0, None
            found.append(hints)
            prepared.append(ready)
            self.stages.matcher += seconds
        return found, prepared

    def match(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *, color_order: str = "rgb",
              input_scale: float = 1.0) -> list[Future]:
        """Start the matcher on frames (one job each, on the matcher's thread) and return at once:
        predict_batch(matched=...) takes them up. A pipelined caller starts frame N+1's while the
        network runs frame N."""
        return [_matcher_pool().submit(self._job, left, right, color_order, input_scale)
                for left, right in zip(lefts, rights)]

    def predict_batch(self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *, color_order: str = "rgb",
                      input_scale: float = 1.0, matched: Sequence[Future] | None = None) -> list[Prediction]:
        """The guided predictions of frames of one size (StereoPredictor.predict_batch's inputs);
        ``matched``: these frames' matcher jobs, started earlier by match (else started here)."""
        self.stages = StageSeconds()
        jobs = list(matched) if matched is not None else self.match(lefts, rights, color_order=color_order,
                                                                     input_scale=input_scale)
        if len(jobs) != len(lefts):
            raise ValueError(f"{len(jobs)} matcher jobs for {len(lefts)} frames")
        shapes = [left.shape[:2] for left in lefts]
        try:
            start = time.perf_counter()
            found, prepared = self._collect(jobs, shapes) if self.predictor.hint_aware else (None, None)
            waited = time.perf_counter()
            disparity, confidence = self.predictor.predict_tensors(lefts, rights, color_order=color_order,
                                                                   input_scale=input_scale, hints=found)
            if self.predictor.device.type == "cuda":
                torch.cuda.synchronize(self.predictor.device)  # the network's time, not its launch
            ran = time.perf_counter()
            if found is None:
                found, prepared = self._collect(jobs, shapes)
                self.stages.wait = time.perf_counter() - ran
            else:
                self.stages.wait = waited - start
            self.stages.network = ran - waited
        finally:  # a failed frame leaves no matcher work queued behind it
            for job in jobs:
                job.cancel()
        start = time.perf_counter()
        with torch.inference_mode():
            if len(prepared) == 1 and prepared[0] is not None:  # one frame, its hints' part done already
                ready = prepared[0]
            else:  # a batch (or a failed matcher): the hints' part here, batched
                ready = fusion.prepare(torch.from_numpy(np.stack(found)).to(self.predictor.device, non_blocking=True))
            disparity, confidence = fusion.fuse(disparity, confidence, prepared=ready,
                                                decided=self.predictor.decided_calibration)
        predictions = [Prediction(disparity=d, confidence=c)
                       for d, c in zip(disparity.cpu().numpy(), confidence.cpu().numpy())]
        self.stages.fusion = time.perf_counter() - start
        return predictions
