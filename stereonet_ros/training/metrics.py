"""The benchmarks' own metrics, summed over pixels so that overall figures weight every
ground-truth pixel equally (KITTI and Middlebury conventions).

EPE: mean |d - d_gt| (px); EPE-noc: the same over non-occluded pixels, where a mask exists;
bad-1/2/3: % of pixels with error > 1/2/3 px; D1 (KITTI): % with error > 3 px AND > 5 % of d_gt;
subpixel precision (paper, section 4.2): mean error over the pixels matched correctly at integer
level, i.e. with error < 1 px.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from stereonet_ros.core.loss import valid_ground_truth


@dataclasses.dataclass
class Accumulator:
    """Sums over pixels, so overall metrics weight every ground-truth pixel equally."""

    pixels: int = 0
    abs_error: float = 0.0
    noc_pixels: int = 0
    noc_error: float = 0.0
    bad: dict = dataclasses.field(default_factory=lambda: {1: 0, 2: 0, 3: 0})
    d1: int = 0
    subpixel_pixels: int = 0
    subpixel_error: float = 0.0

    def add(self, prediction: np.ndarray, target: np.ndarray, nonoccluded: np.ndarray | None = None, *,
            max_disparity: float = math.inf) -> None:
        """One scene: prediction and target (H, W) in pixels; pixels count where the ground truth
        is valid (valid_ground_truth, up to ``max_disparity``) and the prediction finite."""
        valid = valid_ground_truth(target, max_disparity) & np.isfinite(prediction)
        error = np.abs(prediction[valid] - target[valid])
        self.pixels += int(valid.sum())
        self.abs_error += float(error.sum())
        for threshold in self.bad:
            self.bad[threshold] += int((error > threshold).sum())
        self.d1 += int(((error > 3) & (error > 0.05 * target[valid])).sum())
        correct = error < 1.0
        self.subpixel_pixels += int(correct.sum())
        self.subpixel_error += float(error[correct].sum())
        if nonoccluded is not None:
            noc = valid & nonoccluded
            self.noc_pixels += int(noc.sum())
            self.noc_error += float(np.abs(prediction[noc] - target[noc]).sum())

    def merge(self, other: Accumulator) -> None:
        self.pixels += other.pixels
        self.abs_error += other.abs_error
        self.noc_pixels += other.noc_pixels
        self.noc_error += other.noc_error
        for threshold in self.bad:
            self.bad[threshold] += other.bad[threshold]
        self.d1 += other.d1
        self.subpixel_pixels += other.subpixel_pixels
        self.subpixel_error += other.subpixel_error

    def metrics(self) -> dict:
        pct = lambda count: 100.0 * count / self.pixels if self.pixels else float("nan")  # noqa: E731
        return {
            "epe": self.abs_error / self.pixels if self.pixels else float("nan"),
            "epe_noc": self.noc_error / self.noc_pixels if self.noc_pixels else None,
            "bad1": pct(self.bad[1]), "bad2": pct(self.bad[2]), "bad3": pct(self.bad[3]), "d1": pct(self.d1),
            "subpixel": self.subpixel_error / self.subpixel_pixels if self.subpixel_pixels else float("nan"),
            "pixels": self.pixels,
        }
