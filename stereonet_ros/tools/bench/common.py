"""What the benchmarks share: the bundled pair at any size, and the model-only timing they
compare the end-to-end figures with."""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np

from stereonet_ros.core.predictor import StereoPredictor
from stereonet_ros.data.sample import load_sample_pair


def scaled_sample(width: int, height: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """The bundled pair resized to width x height (area filter) and its calibration scaled to it:
    fx, fy, cx_left, cx_right, cy in pixels, baseline in metres."""
    sample = load_sample_pair()
    scale = width / sample.left.shape[1]
    left, right = (cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
                   for image in (sample.left, sample.right))
    return left, right, {"fx": sample.fx * scale, "fy": sample.fx * scale, "cx_left": sample.cx_left * scale,
                         "cx_right": sample.cx_right * scale, "cy": sample.cy * scale, "baseline": sample.baseline}


def model_only_ms(predictor: StereoPredictor, left: np.ndarray, right: np.ndarray, *, repeats: int = 5) -> float:
    """Median ms of predictor.predict on one pair, after one warm-up call (allocation, compilation)."""
    predictor.predict(left, right)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        predictor.predict(left, right)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3
