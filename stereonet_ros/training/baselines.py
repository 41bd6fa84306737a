"""Classical stereo matchers, run beside the network in the same process, named for what they are.

* ``sgbm``: OpenCV's semi-global block matching, 3-way, block 5, P1 = 8 * 5^2, P2 = 32 * 5^2,
  uniqueness 10, speckle window 100 / range 2, left-right check 1 px: the strongest classical
  matcher we know how to configure, and the target the network must beat.
* ``stereo_image_proc``: what a ROS user gets today from stereo_image_proc's disparity node with
  its default parameters: OpenCV block matching (StereoBM), prefilter size 9 and cap 31,
  correlation window 15, texture threshold 10, uniqueness 15, speckle size 100 / range 4.
  Its disparity_range default (64) would cut most benchmark scenes short, so both matchers search
  each scene's range, rounded up to a multiple of 16 as OpenCV requires.

Each returns (disparity with holes filled from the left, the mask of pixels it computed).
"""

from __future__ import annotations

import cv2
import numpy as np

# fill_from_left lives with the matcher (the guide's no-network row fills its holes alike)
from stereonet_ros.core.matcher import fill_from_left, grey, make_sgbm


def _search_range(max_disparity: float) -> int:
    return int(np.ceil(max(max_disparity, 16) / 16.0) * 16)


def sgbm_matcher(max_disparity: float, *, mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY, block_size: int = 5):
    """OpenCV StereoSGBM as the ``sgbm`` baseline runs it (module docstring), for this range."""
    return make_sgbm(_search_range(max_disparity), block_size=block_size, uniqueness=10, left_right_px=1,
                     speckle_window=100, speckle_range=2, mode=mode)


def stereo_image_proc_matcher(max_disparity: float):
    """OpenCV StereoBM with stereo_image_proc's default parameters (module docstring)."""
    matcher = cv2.StereoBM_create(numDisparities=_search_range(max_disparity), blockSize=15)
    matcher.setPreFilterSize(9)
    matcher.setPreFilterCap(31)
    matcher.setTextureThreshold(10)
    matcher.setUniquenessRatio(15)
    matcher.setSpeckleWindowSize(100)
    matcher.setSpeckleRange(4)
    matcher.setDisp12MaxDiff(-1)  # stereo_image_proc's 0 applies to its SGBM mode only
    return matcher


class MatcherBaseline:
    """A classical matcher on grey images; returns (disparity with holes filled from the left,
    the mask of pixels it computed), both (H, W), pixels."""

    def __init__(self, make_matcher) -> None:
        self.make_matcher = make_matcher

    def __call__(self, left: np.ndarray, right: np.ndarray, max_disparity: float) -> tuple[np.ndarray, np.ndarray]:
        raw = self.make_matcher(max_disparity).compute(grey(left), grey(right)).astype(np.float32) / 16.0
        valid = raw > 0
        return fill_from_left(raw, valid), valid


class SGBMBaseline(MatcherBaseline):
    def __init__(self) -> None:
        super().__init__(sgbm_matcher)


class StereoImageProcBaseline(MatcherBaseline):
    def __init__(self) -> None:
        super().__init__(stereo_image_proc_matcher)


BASELINES = {"sgbm": SGBMBaseline, "stereo_image_proc": StereoImageProcBaseline}
