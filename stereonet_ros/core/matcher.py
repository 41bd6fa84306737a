"""The classical matcher: OpenCV SGBM with a left-right check, and its confident pixels.

One home for the teacher's labels (data/teacher.py), the evaluator's baselines
(training/baselines.py) and, later, the frame's guide: each runs the same matcher with the same
settings. Pure OpenCV and numpy, no torch or ROS.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np

SGBM_INVALID = -16  # OpenCV's fixed-point "no disparity" for minDisparity = 0: (0 - 1) * 16


@dataclasses.dataclass(frozen=True)
class MatcherSettings:
    """OpenCV StereoSGBM's settings for confident pixels (3-way, P1 = 8 b^2, P2 = 32 b^2 on grey images).

    max_disparity: search range in pixels of the pair as stored (rounded up to a multiple of 16 and
    kept below the image width). uniqueness: percent by which the best cost must beat the second
    (SGBM's uniquenessRatio; the evaluator's baseline uses 10, the teacher's labels a stricter 15).
    left_right_px: largest left-right disparity difference kept (disp12MaxDiff). speckle_window,
    speckle_range: blobs of fewer pixels, within that disparity range, are removed.
    """

    max_disparity: int = 192
    block_size: int = 5
    uniqueness: int = 15
    left_right_px: int = 1
    speckle_window: int = 100
    speckle_range: int = 2

    def search_range(self, width: int) -> int:
        wanted = int(np.ceil(max(self.max_disparity, 16) / 16.0) * 16)
        below_width = (width - 1) // 16 * 16
        if below_width < 16:
            raise ValueError(f"an image {width} px wide is too narrow for the teacher (at least 17 px)")
        return min(wanted, below_width)

    def key(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


def make_sgbm(num_disparities: int, *, block_size: int = 5, uniqueness: int = 10, left_right_px: int = 1,
              speckle_window: int = 100, speckle_range: int = 2, mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY):
    """OpenCV StereoSGBM with the smoothness penalties of OpenCV's sample (P1 = 8 b^2, P2 = 32 b^2)."""
    return cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block_size,
                                 P1=8 * block_size ** 2, P2=32 * block_size ** 2, disp12MaxDiff=left_right_px,
                                 uniquenessRatio=uniqueness, speckleWindowSize=speckle_window,
                                 speckleRange=speckle_range, mode=mode)


GUIDES = ("none", "sgbm")  # the guide parameter's values: no matcher, or SGBM's confident pixels
# The probability that a confident SGBM pixel is within 2 px of the truth: 1 - its bad-2 on the 53
# labelled training pairs (8.0 %, the model card's teacher section); the confidence of a pixel the
# guide's hint decides.
HINT_CONFIDENCE = 0.92


def grey(image: np.ndarray, color_order: str = "rgb") -> np.ndarray:
    """(H, W, 3) uint8 in ``color_order`` ("rgb" or "bgr") or (H, W) grey -> (H, W) grey uint8."""
    if image.ndim != 3:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if color_order == "bgr" else cv2.COLOR_RGB2GRAY)


def sgbm_raw(left: np.ndarray, right: np.ndarray, settings: MatcherSettings) -> np.ndarray:
    """SGBM's fixed-point output, (H, W) int16, 1/16 px; SGBM_INVALID (or below) where it gave up."""
    if left.shape != right.shape:
        raise ValueError(f"views differ in size ({left.shape[1]}x{left.shape[0]} vs {right.shape[1]}x{right.shape[0]})")
    matcher = make_sgbm(settings.search_range(left.shape[1]), block_size=settings.block_size,
                        uniqueness=settings.uniqueness, left_right_px=settings.left_right_px,
                        speckle_window=settings.speckle_window, speckle_range=settings.speckle_range)
    return matcher.compute(grey(left), grey(right))


def confident_from_raw(raw: np.ndarray) -> np.ndarray:
    """(H, W) float32 px: SGBM's disparity where it kept a positive match, NaN elsewhere."""
    labels = raw.astype(np.float32) / 16.0
    labels[raw <= 0] = np.nan
    return labels


def confident_disparity(left: np.ndarray, right: np.ndarray,
                        settings: MatcherSettings = MatcherSettings()) -> np.ndarray:
    """SGBM's confident pixels for one rectified pair (the teacher's labels): left, right (H, W, 3)
    RGB or (H, W) grey uint8 -> (H, W) float32 px of the left view (x_right = x_left - d), NaN
    where SGBM kept no match."""
    return confident_from_raw(sgbm_raw(left, right, settings))


def guide_hints(left: np.ndarray, right: np.ndarray, settings: MatcherSettings, *,
                color_order: str = "rgb") -> np.ndarray:
    """The guide's hints for one frame: confident_disparity of the pair (uint8 or uint16 images,
    grey or in ``color_order``), (H, W) float32 px, NaN where the matcher is silent. A pair the
    matcher cannot take (narrower than 17 px) has no hints: all NaN."""
    if left.dtype != np.uint8:  # SGBM takes 8-bit images: uint16 as its top byte's range, floats 0..1
        scale = 255.0 / 65535.0 if left.dtype == np.uint16 else 255.0
        left, right = ((image.astype(np.float32) * scale).clip(0, 255).astype(np.uint8) for image in (left, right))
    try:
        raw = sgbm_raw(grey(left, color_order), grey(right, color_order), settings)
    except ValueError:
        return np.full(left.shape[:2], np.nan, dtype=np.float32)
    return confident_from_raw(raw)


def fuse_with_hints(disparity: np.ndarray, hints: np.ndarray) -> np.ndarray:
    """The fixed fusion of the guide's first way (no training): the matcher's confident pixels
    where it has them, the network's disparity elsewhere. disparity: (H, W) float px, the
    network's; hints: (H, W) float px, NaN where the matcher is silent (confident_disparity)."""
    if disparity.shape != hints.shape:
        raise ValueError(f"hints {hints.shape[1]}x{hints.shape[0]} do not match the disparity "
                         f"{disparity.shape[1]}x{disparity.shape[0]}")
    return np.where(np.isfinite(hints), hints, disparity).astype(np.float32)
